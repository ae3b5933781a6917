"""Fast mode blended with the seed head (`fast_seed_share`): the blend, its limits, its
options and how `hsurf eval` reports it."""

from __future__ import annotations

import json

import numpy as np
import pytest

import hsurf
from hsurf import cli
from hsurf.metrics import angle_errors


@pytest.fixture(scope="module")
def sphere() -> tuple[hsurf.Cloud, np.ndarray, np.ndarray]:
    gen = np.random.default_rng(11)
    points = gen.normal(size=(3000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    points += gen.normal(scale=0.01, size=points.shape)  # noisy, so the two heads differ
    indices = gen.choice(3000, 40, replace=False)
    return hsurf.Cloud(points, threads=1), indices, points[indices]


def _engine(**options) -> hsurf.Engine:
    return hsurf.Engine(threads=1, mode="fast", **options)


def test_shares_0_and_1_are_fast_and_per_point_mode(sphere):
    cloud, indices, _ = sphere
    fast = _engine().estimate(cloud, indices)
    seed = hsurf.Engine(threads=1, mode="per-point").estimate(cloud, indices)
    np.testing.assert_array_equal(_engine(fast_seed_share=0.0).estimate(cloud, indices), fast)
    one = _engine(fast_seed_share=1.0).estimate(cloud, indices)
    assert np.max(angle_errors(one, seed)) < 1e-3  # the same axis, up to rounding


def test_a_share_blends_the_sign_aligned_normals(sphere):
    cloud, indices, truth = sphere
    fast = _engine().estimate(cloud, indices).astype(np.float64)
    seed = hsurf.Engine(threads=1, mode="per-point").estimate(cloud, indices).astype(np.float64)
    assert np.max(angle_errors(fast, seed)) > 0.05  # the heads disagree somewhat
    flipped = np.sum(fast * seed, axis=1) < 0
    seed[flipped] *= -1
    expected = 0.75 * fast + 0.25 * seed
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    blended = _engine(fast_seed_share=0.25).estimate(cloud, indices)
    assert blended.dtype == np.float32 and blended.shape == (40, 3)
    np.testing.assert_allclose(blended, expected, atol=2e-6)
    # The blend lies between the two: no farther from either than they are from each other.
    apart = angle_errors(fast, seed)
    assert np.all(angle_errors(blended, fast) <= apart + 1e-3)
    assert np.all(angle_errors(blended, seed) <= apart + 1e-3)
    assert np.sqrt(np.mean(angle_errors(blended, truth) ** 2)) < 5.0


def test_the_share_reaches_estimate_normals_and_is_settable(sphere):
    cloud, indices, _ = sphere
    engine = _engine(fast_seed_share=0.5)
    np.testing.assert_array_equal(
        hsurf.estimate_normals(cloud, indices, threads=1, mode="fast", fast_seed_share=0.5),
        engine.estimate(cloud, indices))
    engine.fast_seed_share = 0
    assert engine.fast_seed_share == 0.0
    np.testing.assert_array_equal(engine.estimate(cloud, indices),
                                  _engine().estimate(cloud, indices))
    # Per-point mode has no fast normals to blend: the share does not apply.
    per_point = hsurf.Engine(threads=1, mode="per-point", fast_seed_share=0.5)
    np.testing.assert_array_equal(
        per_point.estimate(cloud, indices),
        hsurf.Engine(threads=1, mode="per-point").estimate(cloud, indices))


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), float("inf"), "0.5", True, None])
def test_a_bad_share_is_refused(bad):
    with pytest.raises(hsurf.InputError, match=r"fast_seed_share must be a number in \[0, 1\]"):
        _engine(fast_seed_share=bad)
    engine = _engine()
    with pytest.raises(hsurf.InputError, match="fast_seed_share"):
        engine.fast_seed_share = bad
    assert engine.fast_seed_share == 0.0


def test_progress_runs_once_from_0_to_1000_over_both_passes(sphere):
    cloud, indices, _ = sphere
    seen: list[tuple[int, int]] = []
    _engine(fast_seed_share=0.5).estimate(cloud, indices, progress=lambda d, t: seen.append((d, t)))
    assert seen and all(total == 1000 for _, total in seen)
    done = [d for d, _ in seen]
    assert done == sorted(done) and done[-1] == 1000 and min(done) >= 0
    assert any(d <= 500 for d in done) and any(d > 500 for d in done)


def test_rows_without_a_normal_stay_nan():
    # 1,000 copies of one point: the patch of a copy is all copies, so no normal is defined
    # there, by either head; the points of a sphere beside them keep theirs.
    gen = np.random.default_rng(2)
    sphere = gen.normal(size=(800, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    points = np.vstack([np.tile([5.0, 5.0, 5.0], (1000, 1)), sphere])
    normals = _engine(fast_seed_share=0.5).estimate(points, [0, 999, 1500])
    assert normals.shape == (3, 3)
    assert np.isnan(normals[:2]).all() and np.isfinite(normals[2]).all()


def test_eval_names_the_share_and_refuses_a_bad_one(tmp_path, capsys):
    from test_evaluation import make_pcpnet_folder

    folder = make_pcpnet_folder(tmp_path)
    out = tmp_path / "report.json"
    assert cli.main(["eval", str(folder), "--lists", "planes", "--threads", "1", "--pca-k",
                     "32", "--fast-seed-share", "0.33", "--max-queries", "10", "--json",
                     str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "seed share 0.33" in printed
    model = json.loads(out.read_text())["model"]
    assert model["fast_seed_share"] == 0.33 and "seed share 0.33" in model["label"]
    for text in ("1.5", "-1", "nan", "x"):
        with pytest.raises(SystemExit):
            cli.main(["eval", str(folder), "--lists", "planes", "--fast-seed-share", text])
        assert (f"--fast-seed-share: expected a number in [0, 1], got '{text}'"
                in capsys.readouterr().err)
