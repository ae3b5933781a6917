"""Bilateral smoothing of normals (cpp/include/hsurf/smoothing.hpp) and fast mode's use of it."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf

from conftest import noisy_sphere
from reference import angle_deg


def reference_smoothing(cloud: hsurf.Cloud, normals: np.ndarray, queries: np.ndarray, k: int,
                        scale: float, points: np.ndarray, fit: str = "linear") -> np.ndarray:
    """The documented formulas in float64, on the native kNN (same neighbours, same ties)."""
    nbr, d2 = cloud.knn(queries, k)
    d2 = d2.astype(np.float64)
    own = normals[queries].astype(np.float64)
    other = normals[nbr].astype(np.float64)
    cos = np.einsum("ij,ikj->ik", own, other)
    known = np.isfinite(cos)
    cos = np.where(known, cos, 0.0)
    w = np.exp(-2.0 * d2 / d2[:, -1:] - ((1.0 - np.abs(cos)) / scale) ** 2)
    w = np.where(known, np.where(cos < 0, -w, w), 0.0)
    other = np.where(known[..., None], other, 0.0)
    if fit == "constant":
        out = np.einsum("ik,ikj->ij", w, other)
    else:  # weighted linear fit over the tangent plane of the own normal, value at the point
        helper = np.where(np.abs(own[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t1 = np.cross(own, helper)
        with np.errstate(invalid="ignore"):
            t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(own, t1)
        offset = (points[nbr] - points[queries][:, None]) / np.sqrt(d2[:, -1:])[..., None]
        x = np.stack([np.ones_like(cos), np.einsum("ikj,ij->ik", offset, t1),
                      np.einsum("ikj,ij->ik", offset, t2)], axis=-1)
        gram = np.einsum("ik,ika,ikb->iab", np.abs(w), x, x)
        gram[:, [1, 2], [1, 2]] += 1e-3 * gram[:, :1, 0]
        rhs = np.einsum("ik,ika,ikj->iaj", w, x, other)
        finite = np.isfinite(gram).all(axis=(1, 2))
        out = np.full_like(own, np.nan)
        out[finite] = np.linalg.solve(gram[finite], rhs[finite])[:, 0]
    with np.errstate(invalid="ignore"):  # rows of unknown normals: 0 / 0, set to NaN below
        out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[~np.isfinite(own).all(axis=1)] = np.nan
    return out


#: Agreement of the native smoothing with the float64 reference, per fit (the native linear fit
#: reads the cloud's float32 local coordinates).
TOLERANCE = {"constant": 2e-5, "linear": 2e-4}


def box_surface(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on the faces of the cube [-1, 1]^3 (float64) and their face normals."""
    gen = np.random.default_rng(seed)
    axis = gen.integers(0, 3, n)
    side = gen.choice([-1.0, 1.0], n)
    points = gen.uniform(-1.0, 1.0, (n, 3))
    points[np.arange(n), axis] = side
    normals = np.zeros((n, 3), dtype=np.float32)
    normals[np.arange(n), axis] = side
    return points, normals


def perturbed(normals: np.ndarray, degrees: float, seed: int) -> np.ndarray:
    """Unit normals tilted by about `degrees` in random directions, with random signs."""
    gen = np.random.default_rng(seed)
    tilted = normals + np.radians(degrees) * gen.normal(size=normals.shape)
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    return (tilted * gen.choice([-1.0, 1.0], (len(normals), 1))).astype(np.float32)


def test_smoothing_follows_its_formula():
    points, exact = noisy_sphere(3000, seed=11, noise=0.01)
    cloud = hsurf.Cloud(points)
    normals = perturbed(exact, 15.0, seed=12)
    normals[[5, 77, 400]] = np.nan  # unknown normals: skipped as neighbours, NaN as results
    everything = np.arange(len(points))
    for fit in ("linear", "constant"):
        for k, scale in ((16, 0.1), (64, 0.3), (5000, 0.05)):  # k above the size: all points
            got = cloud._native.smooth_normals(normals, None, k, scale, 2, fit=fit)
            want = reference_smoothing(cloud, normals, everything, min(k, len(points)), scale,
                                       points, fit)
            assert np.isnan(got[[5, 77, 400]]).all()
            finite = np.isfinite(want).all(axis=1)
            assert finite.sum() == len(points) - 3
            np.testing.assert_allclose(got[finite], want[finite], atol=TOLERANCE[fit])
        some = np.array([3, 5, 2999, 3], dtype=np.int64)
        got = cloud._native.smooth_normals(normals, some, 16, 0.1, 1, fit=fit)
        np.testing.assert_allclose(
            got, reference_smoothing(cloud, normals, some, 16, 0.1, points, fit),
            atol=TOLERANCE[fit])
    np.testing.assert_array_equal(cloud._native.smooth_normals(normals, None, 16, 0.1, 1),
                                  cloud._native.smooth_normals(normals, None, 16, 0.1, 1,
                                                               fit="linear"))  # the default
    np.testing.assert_array_equal(cloud._native.smooth_normals(normals, None, 1, 0.1, 1),
                                  normals)  # k = 1: unchanged


def test_smoothing_removes_noise_and_keeps_edges():
    points, exact = box_surface(30000, seed=13)
    cloud = hsurf.Cloud(points)
    noisy = perturbed(exact, 10.0, seed=14)
    blurred = cloud._native.smooth_normals(noisy, None, 64, 1e3, 2, fit="constant")  # no angle
    edge_gap = np.sort(1.0 - np.abs(points), axis=1)[:, 1]  # distance to the nearest edge
    near = edge_gap < 0.02
    blur = angle_deg(blurred, exact)[near]
    assert np.median(blur) > 15.0
    for fit in ("linear", "constant"):
        smoothed = cloud._native.smooth_normals(noisy, None, 64, 0.1, 2, fit=fit)
        before, after = angle_deg(noisy, exact), angle_deg(smoothed, exact)
        assert np.sqrt(np.mean(after[~near] ** 2)) < 0.5 * np.sqrt(np.mean(before[~near] ** 2))
        # Beside an edge a plain mean mixes the two faces; the angle weight keeps them apart.
        # (measured: median 11.6 degrees before, 21.7 after a plain mean, 4.1 after smoothing)
        assert np.median(after[near]) < 0.5 * np.median(before[near]) < 0.5 * np.median(blur)


def test_linear_fit_is_unbiased_where_the_neighbours_lie_on_one_side():
    # Exact normals of a unit sphere cut at the plane x = 0: at the cut, every neighbour lies on
    # one side, and their mean normal leans towards it; the linear fit removes that lean.
    points, exact = noisy_sphere(40000, seed=22)
    keep = points[:, 0] < 0.0
    points, exact = points[keep], exact[keep]
    cloud = hsurf.Cloud(points)
    border = np.flatnonzero(points[:, 0] > -0.02)
    inner = np.flatnonzero(points[:, 0] < -0.5)
    err = {fit: angle_deg(hsurf.smooth_normals(cloud, exact, k=128, fit=fit), exact)
           for fit in ("linear", "constant")}
    # (measured: 2.64 degrees on average at the cut for the mean, 0.04 for the linear fit)
    assert np.mean(err["constant"][border]) > 2.0  # the mean's lean at the cut
    assert np.mean(err["linear"][border]) < 0.05 * np.mean(err["constant"][border])
    assert np.max(err["linear"][inner]) < 0.05  # and nothing lost away from the cut


def test_smoothing_rejects_bad_options():
    points, exact = noisy_sphere(500, seed=15)
    cloud = hsurf.Cloud(points)._native
    with pytest.raises(hsurf.InputError, match="angle_scale"):
        cloud.smooth_normals(exact, None, 16, 0.0, 1)
    with pytest.raises(hsurf.InputError, match="neighbors"):
        cloud.smooth_normals(exact, None, -1, 0.1, 1)
    with pytest.raises(hsurf.InputError, match="shape"):
        cloud.smooth_normals(exact[:10], None, 16, 0.1, 1)
    with pytest.raises(hsurf.InputError, match="'linear' or 'constant', not 'mean'"):
        cloud.smooth_normals(exact, None, 16, 0.1, 1, fit="mean")


def test_public_smoothing_takes_any_normals_and_follows_the_formula():
    points, exact = noisy_sphere(2000, seed=18, noise=0.01)
    unit = perturbed(exact, 15.0, seed=19)
    unit[[7, 8]] = np.nan
    gen = np.random.default_rng(20)
    scaled = unit.astype(np.float64) * gen.uniform(0.1, 50.0, (len(unit), 1))  # any length
    scaled[9] = 0.0  # zero length: unknown, like NaN
    unit[9] = np.nan
    scaled[10] = unit[10].astype(np.float64) * 1e300  # no overflow
    cloud = hsurf.Cloud(points)
    everything = np.arange(len(points))
    for fit in ("linear", "constant"):
        want = reference_smoothing(cloud, unit, everything, 24, 0.2, points, fit)
        for source in (points, cloud):
            got = hsurf.smooth_normals(source, scaled, k=24, angle_scale=0.2, fit=fit)
            assert got.dtype == np.float32 and got.shape == (len(points), 3)
            assert np.isnan(got[[7, 8, 9]]).all()
            finite = np.isfinite(want).all(axis=1)
            np.testing.assert_allclose(got[finite], want[finite], atol=TOLERANCE[fit])
        some = np.array([9, 0, 1999, 0])
        np.testing.assert_allclose(hsurf.smooth_normals(points, scaled, k=24, indices=some,
                                                        angle_scale=0.2, fit=fit),
                                   want[some], atol=TOLERANCE[fit])
    assert hsurf.smooth_normals(points, scaled, indices=np.zeros(0, np.int64)).shape == (0, 3)
    # The default is fast mode's smoothing (k 128, linear fit); k = 1 only makes the normals
    # unit length.
    np.testing.assert_allclose(hsurf.smooth_normals(points, unit),
                               reference_smoothing(cloud, unit, everything, 128, 0.1, points),
                               atol=TOLERANCE["linear"])
    np.testing.assert_allclose(hsurf.smooth_normals(points, scaled, k=1), unit, atol=1e-6)


def test_public_smoothing_normalises_in_blocks_with_the_same_result(monkeypatch):
    import hsurf.smoothing as smoothing

    points, exact = noisy_sphere(500, seed=22, noise=0.01)
    gen = np.random.default_rng(23)
    scaled = perturbed(exact, 10.0, seed=24).astype(np.float64) * gen.uniform(0.1, 9.0, (500, 1))
    scaled[[3, 250]] = np.nan
    scaled[[4, 499]] = 0.0
    scaled[5] *= 1e300
    whole = {k: hsurf.smooth_normals(points, scaled, k=k) for k in (1, 24)}
    assert np.isnan(whole[1][[3, 4, 250, 499]]).all()
    monkeypatch.setattr(smoothing, "UNIT_BLOCK_ROWS", 7)  # 72 blocks, the last one short
    for k, want in whole.items():
        np.testing.assert_array_equal(hsurf.smooth_normals(points, scaled, k=k), want)
    # Infinite rows are all counted, wherever they are; the first one is named.
    scaled[[12, 13, 480]] = np.inf
    with pytest.raises(hsurf.InputError, match="infinite values in 3 row.*row 12"):
        hsurf.smooth_normals(points, scaled)


@pytest.mark.parametrize(("change", "message"), [
    ({"normals": np.zeros((10, 3))}, r"shape \(500, 3\)"),
    ({"normals": np.full((500, 3), "a")}, "real numbers"),
    ({"normals": np.full((500, 3), np.inf)}, "infinite values in 500 row"),
    ({"k": 0}, "k"), ({"k": 501}, "k"), ({"k": 2.5}, "k"),
    ({"angle_scale": 0.0}, "angle_scale"), ({"angle_scale": float("nan")}, "angle_scale"),
    ({"angle_scale": "0.1"}, "angle_scale"),
    ({"indices": np.array([True, False])}, "boolean"), ({"indices": [500]}, "out of range"),
    ({"fit": "quadratic"}, "fit must be one of linear, constant"), ({"fit": None}, "fit"),
])
def test_public_smoothing_rejects_bad_input(change, message):
    points, exact = noisy_sphere(500, seed=21)
    args = {"normals": exact, **change}
    with pytest.raises(hsurf.InputError, match=message):
        hsurf.smooth_normals(points, **args)


def test_fast_mode_smooths_its_merged_normals(fast_model):
    points, _ = noisy_sphere(6000, seed=16, noise=0.02)
    cloud = hsurf.Cloud(points)
    merged = hsurf.Engine(fast_model, mode="fast", fast_smoothing=0, threads=2).estimate(cloud)
    engine = hsurf.Engine(fast_model, mode="fast", fast_smoothing=32, fast_smoothing_min=0,
                          threads=2)  # a fixed k, as the reference smooths
    assert engine.fast_smoothing == 32 and engine.fast_smoothing_fit == "linear"
    everything = np.arange(len(points))
    for fit in ("constant", "linear"):
        engine.fast_smoothing_fit = fit
        np.testing.assert_allclose(engine.estimate(cloud),
                                   reference_smoothing(cloud, merged, everything, 32, 0.1,
                                                       points, fit),
                                   atol=TOLERANCE[fit])
    assert angle_deg(engine.estimate(cloud), merged).max() > 0.5  # smoothing changed them
    # Selected points: fast mode runs on them and their 32 nearest, then smooths them.
    idx = np.arange(0, 6000, 97)
    support = np.unique(cloud.knn(idx, 32)[0])
    partial = np.full((len(points), 3), np.nan, dtype=np.float32)
    partial[support] = hsurf.Engine(fast_model, mode="fast", fast_smoothing=0,
                                    threads=2).estimate(cloud, support)
    np.testing.assert_allclose(engine.estimate(cloud, idx),
                               reference_smoothing(cloud, partial, idx, 32, 0.1, points),
                               atol=TOLERANCE["linear"])
    calls = []
    engine.estimate(cloud, idx, progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (len(idx), len(idx))


@pytest.mark.parametrize("value", [-1, 1.5, True, "8", 1025])
def test_fast_smoothing_must_be_a_small_non_negative_integer(fast_model, value):
    with pytest.raises(hsurf.InputError, match="fast_smoothing"):
        hsurf.Engine(fast_model, fast_smoothing=value)


@pytest.mark.parametrize("value", ["mean", "", None, 1])
def test_fast_smoothing_fit_must_be_linear_or_constant(fast_model, value):
    with pytest.raises(hsurf.InputError, match="fast_smoothing_fit must be one of linear"):
        hsurf.Engine(fast_model, fast_smoothing_fit=value)
    engine = hsurf.Engine(fast_model)
    with pytest.raises(hsurf.InputError, match="fast_smoothing_fit"):
        engine.fast_smoothing_fit = value
    assert engine.fast_smoothing_fit == "linear"


def test_per_point_mode_does_not_smooth(fast_model):
    points, _ = noisy_sphere(3000, seed=17, noise=0.02)
    a = hsurf.Engine(fast_model, mode="per-point", fast_smoothing=0).estimate(points)
    b = hsurf.Engine(fast_model, mode="per-point", fast_smoothing=64).estimate(points)
    np.testing.assert_array_equal(a, b)
