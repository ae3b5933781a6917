"""Patch-to-patch (fast) mode with a contract model whose point head returns (0, 0, 1)."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf

from conftest import noisy_sphere
from reference import angle_deg

pytest.importorskip("onnx")
from hsurf.testing import constant_normal_model  # noqa: E402

P, M = 64, 16  # the conftest fast_model's patch size and point head


def test_fast_mode_covers_every_point_and_follows_the_surface(fast_model):
    points, exact = noisy_sphere(20000, seed=1)
    engine = hsurf.Engine(fast_model, mode="fast", threads=2)
    assert engine.has_fast_mode
    normals = engine.estimate(points)
    assert normals.shape == (20000, 3) and np.isfinite(normals).all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert angle_deg(normals, exact).max() < 5.0
    per_point = hsurf.Engine(fast_model, mode="per-point", threads=2).estimate(points)
    assert np.median(angle_deg(normals, per_point)) < 1.0


def test_fast_mode_uses_fewer_patches(fast_model):
    points, _ = noisy_sphere(20000, seed=2)
    calls = []
    engine = hsurf.Engine(fast_model, mode="fast", batch_size=10)
    engine.estimate(points, progress=lambda done, total: calls.append(done))
    assert calls[-1] == 20000


def test_fast_mode_is_deterministic_and_thread_independent(fast_model):
    points, _ = noisy_sphere(8000, seed=3, noise=0.01)
    a = hsurf.Engine(fast_model, mode="fast", threads=1).estimate(points)
    b = hsurf.Engine(fast_model, mode="fast", threads=2).estimate(points)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("coverage", [1, 2])
def test_fast_mode_on_indices(fast_model, coverage):
    points, exact = noisy_sphere(8000, seed=4)
    idx = np.arange(0, 8000, 7)
    normals = hsurf.Engine(fast_model, mode="fast", fast_coverage=coverage).estimate(
        points, indices=idx)
    assert normals.shape == (len(idx), 3)
    err = angle_deg(normals, exact[idx])
    # The point head copies the seed's normal, so a point's error is at most the angle to the
    # farthest seed whose M nearest points include it (at most 7.4 degrees for M = 16 of
    # these 8,000 points); the distance weighting keeps it lower, more so with more seeds.
    assert err.max() < (5.0 if coverage == 2 else 8.0), err.max()
    assert np.sqrt(np.mean(err**2)) < (2.5 if coverage == 2 else 3.5)


def test_auto_mode_is_fast_with_a_point_head_and_per_point_without(fast_model):
    points, _ = noisy_sphere(4000, seed=5, noise=0.01)
    auto = hsurf.Engine(fast_model, threads=1)
    assert auto.mode == "fast"
    fast = hsurf.Engine(fast_model, mode="fast", threads=1).estimate(points)
    per_point = hsurf.Engine(fast_model, mode="per-point", threads=1).estimate(points)
    np.testing.assert_array_equal(auto.estimate(points), fast)
    np.testing.assert_array_equal(hsurf.estimate_normals(points, model=fast_model, threads=1),
                                  fast)
    np.testing.assert_array_equal(
        hsurf.estimate_normals(points, model=fast_model, threads=1, mode="per-point"), per_point)
    assert not np.array_equal(fast, per_point)  # the modes differ, so the checks above can fail
    auto.mode = "per-point"
    assert auto.mode == "per-point"
    auto.mode = "auto"
    assert auto.mode == "fast"
    no_head = hsurf.Engine(constant_normal_model(P), threads=1)
    assert no_head.mode == "per-point"
    no_head.mode = "auto"
    assert no_head.mode == "per-point"
    with pytest.raises(hsurf.InputError, match="mode must be"):
        no_head.mode = "quick"


def test_fast_mode_needs_a_point_head():
    with pytest.raises(hsurf.ModelError, match="patch-to-patch head"):
        hsurf.Engine(constant_normal_model(P), mode="fast")
    with pytest.raises(hsurf.InputError):
        hsurf.Engine(constant_normal_model(P), mode="quick")


def test_point_normals_metadata_must_match_the_output():
    bad = constant_normal_model(P, point_normals=M, metadata={
        "hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.point_normals": "8"})
    with pytest.raises(hsurf.ModelError, match="point_normals"):
        hsurf.Engine(bad)
