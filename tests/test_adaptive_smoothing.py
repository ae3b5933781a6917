"""Local noise and the adaptive smoothing it drives (cpp/include/hsurf/smoothing.hpp)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import hsurf

from conftest import noisy_sphere
from reference import angle_deg

#: kNoiseNeighbors, kNoiseLow and kNoiseHigh of smoothing.hpp.
NOISE_NEIGHBOURS, NOISE_LOW, NOISE_HIGH = 32, 0.03, 0.10


def reference_noise(cloud: hsurf.Cloud, points: np.ndarray) -> np.ndarray:
    """The documented quadric residual in float64, on the native kNN (same neighbours)."""
    nbr, d2 = cloud.knn(np.arange(len(points)), NOISE_NEIGHBOURS)
    near = points[nbr]
    offsets = near - near.mean(axis=1, keepdims=True)
    _, axes = np.linalg.eigh(np.einsum("ski,skj->sij", offsets, offsets))  # ascending
    local = np.einsum("ski,sij->skj", offsets, axes)
    z, v, u = local[..., 0], local[..., 1], local[..., 2]
    terms = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=-1)
    gram = np.einsum("ska,skb->sab", terms, terms)
    coef = np.linalg.solve(gram, np.einsum("ska,sk->sa", terms, z)[..., None])[..., 0]
    residual = z - np.einsum("ska,sa->sk", terms, coef)
    spacing = np.sqrt(d2[:, 1:].astype(np.float64)).mean(axis=1)
    return np.sqrt((residual ** 2).mean(axis=1)) / spacing


def grid_surface(side: int, height, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """(side^2, 3) float64 points of z = height(x, y) on a jittered grid of spacing 1 / side,
    moved by Gaussian noise of `noise` grid spacings along z."""
    gen = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    xy = (np.column_stack([x.ravel(), y.ravel()]) + gen.uniform(-0.3, 0.3, (side * side, 2)))
    xy /= side
    z = height(xy[:, 0], xy[:, 1]) + noise / side * gen.normal(size=len(xy))
    return np.column_stack([xy, z])


def test_local_noise_follows_its_formula():
    points, _ = noisy_sphere(3000, seed=5, noise=0.01)
    cloud = hsurf.Cloud(points)
    native = hsurf.local_noise(cloud)
    assert native.shape == (3000,) and native.dtype == np.float32
    np.testing.assert_allclose(native, reference_noise(cloud, points), rtol=1e-3, atol=1e-4)
    idx = np.array([7, 7, 2999, 0])
    np.testing.assert_array_equal(hsurf.local_noise(cloud, idx), native[idx])


def test_local_noise_is_zero_on_quadrics_and_grows_with_noise():
    def bowl(x, y):
        return 0.8 * x * x - 0.5 * x * y + 0.3 * y * y

    assert hsurf.local_noise(grid_surface(60, bowl)).max() < 1e-3
    medians = [float(np.median(hsurf.local_noise(grid_surface(60, bowl, noise, seed=1))))
               for noise in (0.05, 0.2, 0.5, 1.0)]
    assert all(a < b for a, b in itertools.pairwise(medians)), medians
    assert medians[0] < NOISE_LOW and medians[-1] > NOISE_HIGH, medians
    # Dimensionless: the same for the cloud scaled and moved far from the origin.
    noisy = grid_surface(40, bowl, 0.3, seed=2)
    np.testing.assert_allclose(hsurf.local_noise(noisy * 1000.0 + 5e5), hsurf.local_noise(noisy),
                               atol=2e-3)


def test_local_noise_of_tiny_and_empty_clouds():
    assert hsurf.local_noise(np.zeros((0, 3))).shape == (0,)
    assert np.all(hsurf.local_noise(np.random.default_rng(0).normal(size=(6, 3))) == 0.0)
    assert np.all(hsurf.local_noise(np.ones((50, 3))) == 0.0)  # all points coincide
    with pytest.raises(hsurf.InputError, match="out of range"):
        hsurf.local_noise(np.zeros((10, 3)), [10])


def adaptive_k(noise: np.ndarray, k_min: int, k: int) -> np.ndarray:
    t = np.clip((noise.astype(np.float32) - np.float32(NOISE_LOW))
                / np.float32(NOISE_HIGH - NOISE_LOW), 0.0, 1.0)
    return np.clip(np.round(k_min * (k / k_min) ** t.astype(np.float64)), k_min, k).astype(int)


@pytest.mark.parametrize("fit", ["linear", "constant"])
def test_adaptive_smoothing_uses_each_points_own_k(fit):
    """Each point is smoothed exactly as a fixed-k smoothing with the k its noise gives."""
    def waves(x, y):
        return 0.05 * np.sin(9 * x) * np.cos(7 * y)

    clean = grid_surface(70, waves, seed=3)
    noisy = grid_surface(70, waves, 1.0, seed=4)
    points = np.concatenate([clean[clean[:, 0] < 0.5], noisy[noisy[:, 0] >= 0.5]])
    gen = np.random.default_rng(6)
    normals = gen.normal(size=points.shape) * 0.1 + [0.0, 0.0, 1.0]
    cloud = hsurf.Cloud(points)
    got = hsurf.smooth_normals(cloud, normals, k=64, min_k=8, fit=fit)
    ks = adaptive_k(hsurf.local_noise(cloud), 8, 64)
    assert (ks == 8).sum() > 500 and (ks == 64).sum() > 500 and ((ks > 8) & (ks < 64)).any()
    want = np.empty_like(got)
    for k in np.unique(ks):
        idx = np.flatnonzero(ks == k)
        want[idx] = hsurf.smooth_normals(cloud, normals, k=int(k), indices=idx, fit=fit)
    np.testing.assert_allclose(got, want, atol=1e-6)
    # min_k 0 or 1, or at least k, is the fixed-k smoothing.
    fixed = hsurf.smooth_normals(cloud, normals, k=64, fit=fit)
    for min_k in (0, 1, 64, 500):
        np.testing.assert_array_equal(hsurf.smooth_normals(cloud, normals, k=64, min_k=min_k,
                                                           fit=fit), fixed)


def test_adaptive_smoothing_keeps_fine_detail_of_a_clean_surface():
    """On a clean wavy surface with slightly perturbed exact normals a wide smoothing blurs
    the waves, the adaptive one (small k there) does not."""
    def waves(x, y):
        return 0.02 * np.sin(25 * x) * np.sin(25 * y)

    points = grid_surface(120, waves, seed=7)
    x, y = points[:, 0], points[:, 1]
    exact = np.column_stack([-0.5 * np.cos(25 * x) * np.sin(25 * y),
                             -0.5 * np.sin(25 * x) * np.cos(25 * y), np.ones_like(x)])
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    gen = np.random.default_rng(8)
    merged = exact + np.radians(2.0) * gen.normal(size=exact.shape)
    inner = np.flatnonzero((np.abs(points[:, :2] - 0.5) < 0.4).all(axis=1))

    def error(normals):
        return float(np.sqrt(np.mean(angle_deg(normals[inner], exact[inner]) ** 2)))

    wide = hsurf.smooth_normals(points, merged, k=128)
    adaptive = hsurf.smooth_normals(points, merged, k=128, min_k=16)
    assert error(adaptive) < 0.8 * error(wide), (error(adaptive), error(wide))


@pytest.mark.parametrize("value", [-1, 2.5, True, "16", None])
def test_min_k_must_be_a_non_negative_integer(value):
    points, exact = noisy_sphere(200, seed=9)
    with pytest.raises(hsurf.InputError, match="min_k"):
        hsurf.smooth_normals(points, exact, k=32, min_k=value)


def test_fast_mode_smooths_adaptively_when_asked(fast_model):
    points, _ = noisy_sphere(4000, seed=10, noise=0.01)
    cloud = hsurf.Cloud(points)
    merged = hsurf.Engine(fast_model, mode="fast", fast_smoothing=0, threads=2).estimate(cloud)
    engine = hsurf.Engine(fast_model, mode="fast", fast_smoothing=48, fast_smoothing_min=8,
                          threads=2)
    assert engine.fast_smoothing_min == 8
    np.testing.assert_allclose(engine.estimate(cloud),
                               hsurf.smooth_normals(cloud, merged, k=48, min_k=8), atol=1e-6)
    assert hsurf.Engine(fast_model).fast_smoothing_min == hsurf.engine.DEFAULT_FAST_SMOOTHING_MIN
    np.testing.assert_allclose(
        hsurf.estimate_normals(cloud, model=fast_model, fast_smoothing=48,
                               fast_smoothing_min=8, threads=2),
        engine.estimate(cloud), atol=1e-6)


@pytest.mark.parametrize("value", [-1, 1.5, True, "8", 1025])
def test_fast_smoothing_min_must_be_a_small_non_negative_integer(fast_model, value):
    with pytest.raises(hsurf.InputError, match="fast_smoothing_min"):
        hsurf.Engine(fast_model, fast_smoothing_min=value)
    engine = hsurf.Engine(fast_model, fast_smoothing_min=4)
    with pytest.raises(hsurf.InputError, match="fast_smoothing_min"):
        engine.fast_smoothing_min = value
    assert engine.fast_smoothing_min == 4
