"""Awkward and wrong input: each case gives a documented result or an hsurf error naming it.

Covers the Python API (Engine, Cloud, extract_patches, pca_normals) and the native module
``hsurf._engine`` called directly with odd arguments. Model-file cases that
tests/test_model_contract.py already has (missing file, text file, half a file, missing
metadata, renamed input/output) are not repeated here.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

import hsurf
from hsurf import _engine

from conftest import noisy_sphere
from reference import angle_deg

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from hsurf.testing import constant_normal_model  # noqa: E402

P = 16
M = 8


@pytest.fixture(scope="module")
def model_bytes() -> bytes:
    return constant_normal_model(P)


@pytest.fixture(scope="module")
def fast_bytes() -> bytes:
    return constant_normal_model(P, point_normals=M)


@pytest.fixture(scope="module")
def engine(model_bytes):
    return hsurf.Engine(model_bytes, threads=2)


@pytest.fixture(scope="module")
def fast_engine(fast_bytes):
    return hsurf.Engine(fast_bytes, threads=2, mode="fast")


@pytest.fixture(scope="module")
def sphere() -> np.ndarray:
    return noisy_sphere(2000, seed=11, noise=0.01)[0]


def unit_rows(normals: np.ndarray) -> bool:
    return bool(np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5))


# --- NaN and infinity ---------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_named_everywhere(engine, sphere, dtype, value):
    points = sphere.astype(dtype)
    points[[4, 1999], [0, 2]] = value
    calls = [
        lambda: engine.estimate(points),
        lambda: hsurf.Cloud(points),
        lambda: hsurf.extract_patches(points, [0], P),
        lambda: hsurf.pca_normals(points),
    ]
    for call in calls:
        with pytest.raises(hsurf.InputError, match=r"2 row\(s\): 4, 1999"):
            call()


def test_non_finite_rows_are_listed_briefly(engine):
    points = np.zeros((3_000_000, 3), dtype=np.float32)
    points[::1000, 1] = np.nan
    with pytest.raises(hsurf.InputError, match=r"3000 row\(s\): 0, 1000, 2000, 3000, 4000, \.\.\."):
        engine.estimate(points)


def test_long_double_overflow_is_reported_as_such(engine):
    if np.finfo(np.longdouble).max <= np.finfo(np.float64).max:
        pytest.skip("long double is float64 on this platform")
    points = np.ones((20, 3), dtype=np.longdouble)
    points[7, 0] = np.longdouble("1e400")
    with pytest.raises(hsurf.InputError, match="after conversion to float64"):
        engine.estimate(points)


def test_native_cloud_rejects_non_finite_values():
    points = np.zeros((5, 3))
    points[3, 1] = np.nan
    with pytest.raises(hsurf.InputError, match="point 3"):
        _engine.Cloud(points)


# --- empty clouds and empty selections ----------------------------------------------------


def test_empty_cloud_results(engine, fast_engine):
    empty = np.zeros((0, 3))
    assert engine.estimate(empty).shape == (0, 3)
    assert fast_engine.estimate(empty).shape == (0, 3)
    assert engine.estimate(empty, indices=[]).shape == (0, 3)
    assert hsurf.pca_normals(empty).shape == (0, 3)
    assert hsurf.pca_normals(empty).dtype == np.float32
    smoothed = hsurf.smooth_normals(empty, np.zeros((0, 3)))
    assert smoothed.shape == (0, 3) and smoothed.dtype == np.float32
    assert hsurf.smooth_normals(empty, np.zeros((0, 3)), indices=[]).shape == (0, 3)
    noise = hsurf.local_noise(empty)
    assert noise.shape == (0,) and noise.dtype == np.float32


def test_empty_cloud_options_are_still_checked(sphere):
    empty = np.zeros((0, 3))
    with pytest.raises(hsurf.InputError, match="k must be an integer >= 3"):
        hsurf.pca_normals(empty, k=-5)
    with pytest.raises(hsurf.InputError, match="k = 1 must be between 3"):
        hsurf.pca_normals(sphere, k=1, indices=[])
    with pytest.raises(hsurf.InputError, match=r"normals must have shape \(0, 3\)"):
        hsurf.smooth_normals(empty, np.zeros((1, 3)))
    with pytest.raises(hsurf.InputError, match="k must be a positive integer"):
        hsurf.smooth_normals(empty, np.zeros((0, 3)), k=0)
    with pytest.raises(hsurf.InputError, match="angle_scale"):
        hsurf.smooth_normals(empty, np.zeros((0, 3)), angle_scale=-1.0)
    with pytest.raises(hsurf.InputError, match="out of range"):
        hsurf.smooth_normals(empty, np.zeros((0, 3)), indices=[0])
    with pytest.raises(hsurf.InputError, match="out of range"):
        hsurf.local_noise(empty, indices=[0])


def test_indices_into_an_empty_cloud_are_out_of_range(engine):
    with pytest.raises(hsurf.InputError, match="out of range for a cloud of 0 points"):
        engine.estimate(np.zeros((0, 3)), indices=[0])
    with pytest.raises(hsurf.InputError, match="out of range"):
        hsurf.pca_normals(np.zeros((0, 3)), indices=[3])


def test_empty_cloud_objects_are_refused():
    with pytest.raises(hsurf.InputError, match="empty"):
        hsurf.Cloud(np.zeros((0, 3)))
    with pytest.raises(hsurf.InputError, match="empty"):
        hsurf.extract_patches(np.zeros((0, 3)), [], 2)


def test_empty_selections_give_empty_arrays(sphere, fast_engine):
    cloud = hsurf.Cloud(sphere)
    idx, d2 = cloud.knn([], 5)
    assert idx.shape == (0, 5) and idx.dtype == np.int64 and d2.dtype == np.float32
    patches, rot, scale, nbr = cloud.patches(np.zeros(0, np.uint8), P, return_neighbors=True)
    assert patches.shape == (0, P, 3) and rot.shape == (0, 3, 3) and scale.shape == (0,)
    assert nbr.shape == (0, P)
    assert hsurf.pca_normals(sphere, indices=[]).shape == (0, 3)
    assert fast_engine.estimate(sphere, indices=[]).shape == (0, 3)


def test_native_empty_cloud():
    cloud = _engine.Cloud(np.zeros((0, 3)))
    assert cloud.size == 0
    with pytest.raises(hsurf.InputError):
        cloud.knn(np.zeros(1, np.int64), 1)
    with pytest.raises(hsurf.InputError):
        cloud.patches(np.zeros(0, np.int64), 2)


# --- fewer points than needed -------------------------------------------------------------


def test_fewer_points_than_the_patch_size(engine, fast_engine):
    points = np.random.default_rng(0).normal(size=(P - 1, 3))
    for eng in (engine, fast_engine):
        with pytest.raises(hsurf.InputError, match=f"has {P - 1} points.*at least {P}"):
            eng.estimate(points)
        with pytest.raises(hsurf.InputError, match="at least"):
            eng.estimate(hsurf.Cloud(points), indices=[0])
    exact = np.random.default_rng(1).normal(size=(P, 3))
    assert np.isfinite(engine.estimate(exact)).all()


def test_neighbourhood_sizes_are_checked_by_name():
    points = np.random.default_rng(0).normal(size=(10, 3))
    cloud = hsurf.Cloud(points)
    with pytest.raises(hsurf.InputError, match="k = 11"):
        cloud.knn([0], 11)
    with pytest.raises(hsurf.InputError, match="k = 0"):
        cloud.knn([0], 0)
    with pytest.raises(hsurf.InputError, match="k = 11"):
        hsurf.pca_normals(points, k=11)
    with pytest.raises(hsurf.InputError, match="k = 2 must be between 3"):
        hsurf.pca_normals(points, k=2)
    for bad in (1, 0, -3, 11):
        with pytest.raises(hsurf.InputError, match="patch_size"):
            hsurf.extract_patches(points, [0], bad)
    for bad in (2.0, True, "3", None):
        with pytest.raises(hsurf.InputError, match="must be an integer"):
            cloud.knn([0], bad)
        with pytest.raises(hsurf.InputError, match="must be an integer"):
            hsurf.pca_normals(points, k=bad)
    # The limits themselves are fine.
    assert cloud.knn([0], 10)[0].shape == (1, 10)
    assert hsurf.extract_patches(points, [0], 10)[0].shape == (1, 10, 3)
    assert np.isfinite(hsurf.pca_normals(points, k=3)).all()


# --- duplicates and clouds of one point ---------------------------------------------------


def test_cloud_of_one_point(engine, fast_engine):
    points = np.full((50_000, 3), 3.25)
    start = time.monotonic()
    normals = engine.estimate(points)
    assert np.isnan(normals).all() and normals.shape == (50_000, 3)
    assert np.isnan(fast_engine.estimate(points)).all()
    assert np.isnan(hsurf.pca_normals(points, k=P)).all()
    patches, rot, scale, nbr = hsurf.extract_patches(points, [0, 777, 49_999], P,
                                                     return_neighbors=True)
    assert (scale == 0).all() and (patches == 0).all()
    np.testing.assert_array_equal(rot, np.broadcast_to(np.eye(3), rot.shape))
    # Ties by lower index: the P lowest indices, whichever copy is asked about.
    np.testing.assert_array_equal(nbr, np.broadcast_to(np.arange(P), nbr.shape))
    idx, d2 = hsurf.Cloud(points).knn([49_999], 5)
    assert (d2 == 0).all() and idx.tolist() == [[0, 1, 2, 3, 4]]
    # Each query costs O(P), not O(number of copies): 50k copies used to take minutes.
    assert time.monotonic() - start < 30


def test_large_coincident_cluster_beside_a_surface(engine):
    surface, _ = noisy_sphere(3000, seed=3)
    cluster = np.zeros((5000, 3))  # e.g. invalid LiDAR returns stored as (0, 0, 0)
    points = np.concatenate([surface, cluster])
    normals = engine.estimate(points)
    assert np.isnan(normals[3000:]).all()
    assert np.isfinite(normals[:3000]).all() and unit_rows(normals[:3000])
    reference = engine.estimate(surface)
    assert angle_deg(normals[:3000], reference).max() < 1e-3


def test_every_point_duplicated(engine, sphere):
    points = np.repeat(sphere, 3, axis=0)  # merged scans: three copies of each point
    normals = engine.estimate(points)
    assert np.isfinite(normals).all() and unit_rows(normals)
    # The copies of a point have the same neighbours (ties by index), so the same normal.
    np.testing.assert_array_equal(normals[0::3], normals[1::3])
    np.testing.assert_array_equal(normals[0::3], normals[2::3])


@pytest.mark.parametrize("smoothing", [0, 32])
def test_copies_get_one_normal_in_fast_mode(fast_bytes, smoothing):
    # A seed's reach can end between two copies of a point, and a copy that is a seed takes
    # the seed head's prediction: without shared accumulation the copies' normals differed by
    # tens of degrees.
    gen = np.random.default_rng(21)
    surface = noisy_sphere(3000, seed=22, noise=0.02)[0]
    copied = gen.choice(3000, 1000, replace=False)
    points = np.concatenate([surface, surface[copied], surface[copied[:300]]])
    engine = hsurf.Engine(fast_bytes, threads=2, mode="fast", fast_smoothing=smoothing)
    normals = engine.estimate(points)
    assert np.isfinite(normals).all() and unit_rows(normals)
    np.testing.assert_array_equal(normals[3000:4000], normals[copied])
    np.testing.assert_array_equal(normals[4000:], normals[copied[:300]])
    # Selected targets: a target and its copy (requested or not) agree with each other.
    targets = np.concatenate([copied[:50], 3000 + np.arange(50, 100)])
    part = engine.estimate(points, indices=targets)
    both = engine.estimate(points, indices=np.concatenate([copied[:50], 3000 + np.arange(50)]))
    np.testing.assert_array_equal(both[:50], both[50:])
    assert np.isfinite(part).all()


def test_coincident_neighbourhood_smaller_than_the_patch(engine):
    gen = np.random.default_rng(5)
    points = np.concatenate([np.zeros((P - 1, 3)), gen.normal(size=(500, 3))])
    normals = engine.estimate(points, indices=[0, P - 2])
    assert np.isfinite(normals).all()  # one other point is enough to define a frame


# --- degenerate geometry ------------------------------------------------------------------


def test_coplanar_points(engine):
    gen = np.random.default_rng(6)
    plane = np.column_stack([gen.uniform(-1, 1, (3000, 2)), np.zeros(3000)])
    normals = engine.estimate(plane)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)
    _, rot, scale = hsurf.extract_patches(plane, np.arange(0, 3000, 100), P)
    np.testing.assert_allclose(np.abs(rot[:, 2, 2]), 1.0, atol=1e-6)
    assert (scale > 0).all()
    tilted = plane @ np.linalg.qr(gen.normal(size=(3, 3)))[0].T
    assert np.isfinite(engine.estimate(tilted)).all()


def test_integer_grid_with_exact_ties(model_bytes):
    # Axis-aligned lattice: many neighbours at exactly equal distances.
    g = np.arange(12, dtype=np.float64)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    one = hsurf.Engine(model_bytes, threads=1).estimate(grid)
    two = hsurf.Engine(model_bytes, threads=2).estimate(grid[::-1].copy())[::-1]
    assert np.isfinite(one).all() and unit_rows(one)
    idx, _ = hsurf.Cloud(grid).knn(np.arange(len(grid)), 7)
    for q in range(0, len(grid), 97):
        d2 = ((grid - grid[q]) ** 2).sum(1)
        order = np.lexsort((np.arange(len(grid)), d2))[:7]  # distance, then lower index
        np.testing.assert_array_equal(idx[q], order)
    assert np.isfinite(two).all()


def test_collinear_points_in_every_api(engine):
    t = np.linspace(-3, 3, 400)
    line = np.column_stack([t, -t, 2 * t]) + 10.0
    direction = np.array([1, -1, 2]) / np.sqrt(6)
    for normals in (engine.estimate(line), hsurf.pca_normals(line, k=P)):
        assert np.isfinite(normals).all() and unit_rows(normals)
        assert np.abs(normals @ direction).max() < 1e-3


def test_two_distinct_locations(engine):
    points = np.concatenate([np.zeros((10, 3)), np.ones((10, 3))])
    normals = engine.estimate(points)  # every patch is a segment: a perpendicular unit vector
    assert np.isfinite(normals).all() and unit_rows(normals)
    assert np.abs(normals @ (np.ones(3) / np.sqrt(3))).max() < 1e-3


def test_tiny_and_huge_scales_give_the_same_normals(engine, sphere):
    reference = engine.estimate(sphere)
    for scale in (1e-10, 1e-6, 1e6, 1e15):
        assert angle_deg(engine.estimate(sphere * scale), reference).max() < 0.05
        assert np.isfinite(hsurf.pca_normals(sphere * scale)).all()


def test_engine_options_set_later_and_progress_are_checked(fast_bytes, sphere):
    fast = hsurf.Engine(fast_bytes, threads=1)
    with pytest.raises(hsurf.InputError, match=f"fast_coverage = {M + 1} must be at most the "
                                               f"model's point_normals .{M}."):
        fast.fast_coverage = M + 1
    fast.fast_coverage = M
    with pytest.raises(hsurf.InputError, match="progress must be a callable"):
        fast.estimate(sphere, progress=5)


# --- huge coordinates ---------------------------------------------------------------------


def test_utm_coordinates_in_patches_and_pca(sphere):
    local = sphere * 20.0
    utm = local + np.array([612345.678, 5712345.678, 120.0])
    cloud = hsurf.Cloud(utm)
    np.testing.assert_allclose(cloud.origin, utm.min(0) / 2 + utm.max(0) / 2, rtol=1e-12)
    q = np.arange(0, 2000, 50)
    a = hsurf.extract_patches(local, q, P)
    b = hsurf.extract_patches(utm, q, P)
    np.testing.assert_allclose(a[0], b[0], atol=1e-4)
    np.testing.assert_allclose(a[2], b[2], rtol=1e-5)
    assert angle_deg(hsurf.pca_normals(local), hsurf.pca_normals(utm)).max() < 0.01


def test_extent_beyond_the_float32_geometry_is_refused(engine):
    points = np.random.default_rng(0).normal(size=(100, 3))
    points[0, 1] = 2e18
    with pytest.raises(hsurf.InputError, match="spans 2e\\+18 units along axis 1"):
        engine.estimate(points)
    with pytest.raises(hsurf.InputError, match="spans"):
        hsurf.Cloud(np.array([[-3e38, 0, 0], [3e38, 0, 0], [0, 0, 0]], dtype=np.float32))
    points[0, 1] = 5e17  # within the limit: accepted, the other points all coincide
    normals = engine.estimate(points)
    assert normals.shape == (100, 3)


def test_far_away_but_small_cloud(engine, sphere):
    far = sphere * 1000.0 + 1e12  # a huge offset, a small extent: re-centred, still precise
    assert angle_deg(engine.estimate(far), engine.estimate(sphere)).max() < 0.05
    tiny = np.full((100, 3), 1e300)
    tiny[:, 0] += np.arange(100) * 1e285  # near DBL_MAX, extent 1e287: refused, not overflowed
    with pytest.raises(hsurf.InputError, match="spans"):
        engine.estimate(tiny)


# --- dtypes and memory layouts ------------------------------------------------------------


@pytest.mark.parametrize("dtype", ["int8", "int16", "int32", "int64", "uint8", "uint16",
                                   "uint32", "uint64", "float16", ">f4", ">f8", "<f8",
                                   "longdouble"])
def test_every_real_dtype_is_accepted(engine, dtype):
    gen = np.random.default_rng(2)
    base = gen.integers(0, 100, size=(800, 3))
    points = base.astype(dtype)
    expected = engine.estimate(base.astype(np.float64))
    np.testing.assert_array_equal(engine.estimate(points), expected)
    np.testing.assert_array_equal(hsurf.pca_normals(points, k=P), hsurf.pca_normals(base, k=P))


@pytest.mark.parametrize("bad", [
    np.zeros((10, 3), dtype=bool),
    np.zeros((10, 3), dtype=complex),
    np.zeros((10, 3), dtype="datetime64[s]"),
    np.zeros((10, 3), dtype=object),
    np.zeros(10, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")]),
    np.array([["a", "b", "c"]]),
])
def test_non_real_dtypes_are_refused(engine, bad):
    with pytest.raises(hsurf.InputError):
        engine.estimate(bad)
    with pytest.raises(hsurf.InputError):
        hsurf.Cloud(bad)


def test_layouts_give_identical_results(engine, sphere):
    reference = engine.estimate(sphere)
    reversed_rows = sphere[::-1]  # negative row stride
    np.testing.assert_array_equal(engine.estimate(reversed_rows)[::-1], reference)
    columns = np.ascontiguousarray(sphere[:, ::-1])[:, ::-1]  # negative column stride
    np.testing.assert_array_equal(engine.estimate(columns), reference)
    buffer = bytearray(sphere.nbytes + 1)
    unaligned = np.frombuffer(buffer, dtype=np.float64, count=sphere.size, offset=1)
    unaligned = unaligned.reshape(sphere.shape)
    unaligned[...] = sphere
    assert not unaligned.flags.aligned
    np.testing.assert_array_equal(engine.estimate(unaligned), reference)
    readonly = np.asfortranarray(sphere)
    readonly.setflags(write=False)
    np.testing.assert_array_equal(engine.estimate(readonly), reference)
    np.testing.assert_array_equal(engine.estimate(sphere.tolist()), reference)
    np.testing.assert_array_equal(engine.estimate(memoryview(sphere)), reference)


def test_broadcast_zero_stride_array(engine):
    points = np.broadcast_to(np.array([1.0, 2.0, 3.0]), (500, 3))  # read-only, stride 0
    assert np.isnan(engine.estimate(points)).all()


def test_objects_with_a_points_attribute(engine, sphere):
    class FakeOpen3dCloud:
        points = sphere

    np.testing.assert_array_equal(engine.estimate(FakeOpen3dCloud()), engine.estimate(sphere))


@pytest.mark.parametrize("bad", [
    np.zeros(30), np.zeros((10, 2)), np.zeros((10, 4)), np.zeros((3, 10)),
    np.zeros((2, 10, 3)), np.float64(1.0), [[1, 2, 3], [4, 5]], "points", None, {1, 2, 3},
])
def test_wrong_shapes_and_ranks(engine, bad):
    for call in (engine.estimate, hsurf.Cloud, hsurf.pca_normals):
        with pytest.raises(hsurf.InputError):
            call(bad)
    with pytest.raises(hsurf.InputError):
        hsurf.extract_patches(bad, [0], 2)


# --- indices ------------------------------------------------------------------------------


def test_index_dtypes_and_layouts(engine, sphere):
    full = engine.estimate(sphere)
    picks = np.array([5, 0, 1999, 5, 17])
    for idx in (picks.astype(np.int8 if picks.max() < 128 else np.int16), picks.astype(np.uint16),
                picks.astype(np.uint64), picks.tolist(), tuple(picks),
                np.repeat(picks, 2)[::2], [np.int32(i) for i in picks]):
        np.testing.assert_array_equal(engine.estimate(sphere, indices=idx), full[picks])


@pytest.mark.parametrize("bad, message", [
    ([0, 2000], "index 2000 is out of range"),
    ([-1], "index -1 is out of range"),
    (np.array([2**63 + 3], dtype=np.uint64), "out of range"),
    (np.array([2**70], dtype=object), "must be integers"),
    ([0.0, 1.0], "must be integers"),
    (np.array([True, False]), "boolean array.*flatnonzero"),
    ([[0, 1]], "one-dimensional"),
    (3, "one-dimensional"),
    ([[0, 1], [2]], "cannot be read as an array"),
    ("0", "one-dimensional"),
    ([1 + 2j], "must be integers"),
])
def test_bad_indices_everywhere(engine, fast_engine, sphere, bad, message):
    cloud = hsurf.Cloud(sphere)
    calls = [
        lambda: engine.estimate(sphere, indices=bad),
        lambda: fast_engine.estimate(cloud, indices=bad),
        lambda: cloud.knn(bad, 3),
        lambda: cloud.patches(bad, P),
        lambda: hsurf.extract_patches(sphere, bad, P),
        lambda: hsurf.pca_normals(sphere, indices=bad),
    ]
    for call in calls:
        with pytest.raises(hsurf.InputError, match=message):
            call()


def test_repeated_indices_in_fast_mode(fast_engine, sphere):
    picks = np.array([9, 9, 3, 1500, 3, 9])
    unique = fast_engine.estimate(sphere, indices=[9, 3, 1500])
    repeated = fast_engine.estimate(sphere, indices=picks)
    np.testing.assert_array_equal(repeated, unique[[0, 0, 1, 2, 1, 0]])
    assert np.isfinite(repeated).all()
    calls = []
    fast_engine.estimate(sphere, indices=picks, progress=lambda d, t: calls.append((d, t)))
    assert calls[-1] == (6, 6)


# --- options ------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [
    {"threads": 0}, {"threads": -2}, {"threads": 1025}, {"threads": 2.0}, {"threads": "2"},
    {"threads": True}, {"batch_size": 0}, {"batch_size": -5}, {"batch_size": 2**40},
    {"batch_size": 8.0}, {"batch_size": 2**20 + 1}, {"memory_budget_mb": 0},
    {"memory_budget_mb": -1},
    {"memory_budget_mb": float("nan")}, {"memory_budget_mb": float("inf")},
    {"memory_budget_mb": "64"}, {"device": "gpu"}, {"mode": "slow"},
    {"fast_reach": 0.0}, {"fast_reach": 1.5}, {"fast_reach": float("nan")},
    {"fast_reach": "1"}, {"fast_coverage": 0}, {"fast_coverage": 1.0},
])
def test_bad_engine_options(fast_bytes, kwargs):
    with pytest.raises(hsurf.InputError):
        hsurf.Engine(fast_bytes, **kwargs)


@pytest.mark.parametrize(("name", "value"), [
    ("fast_coverage", 0), ("fast_coverage", 2.0), ("fast_reach", 0.0), ("fast_reach", "1"),
    ("fast_smoothing", -1), ("fast_smoothing", 1025), ("fast_smoothing", True),
    ("fast_smoothing_min", -1), ("fast_smoothing_min", 1025), ("fast_smoothing_min", 2.5),
])
def test_fast_options_set_later_are_checked_too(fast_bytes, name, value):
    engine = hsurf.Engine(fast_bytes, mode="fast")
    before = getattr(engine, name)
    with pytest.raises(hsurf.InputError, match=name):
        setattr(engine, name, value)
    assert getattr(engine, name) == before


def test_fast_coverage_is_bounded_by_the_point_head(fast_bytes):
    assert hsurf.Engine(fast_bytes, mode="fast", fast_coverage=M).fast_coverage == M
    with pytest.raises(hsurf.InputError, match="fast_coverage = 9 must be at most"):
        hsurf.Engine(fast_bytes, mode="fast", fast_coverage=M + 1)


def test_default_coverage_fits_a_one_point_head(fast_bytes, sphere):
    """The default coverage (2) is lowered to M for a model predicting M = 1 point; asked for
    explicitly, 2 is an error naming the limit."""
    from hsurf.engine import DEFAULT_FAST_COVERAGE

    one = constant_normal_model(P, point_normals=1)
    assert DEFAULT_FAST_COVERAGE == 2
    engine = hsurf.Engine(one)
    assert (engine.mode, engine.fast_coverage) == ("fast", 1)
    assert np.isfinite(engine.estimate(sphere)).all()
    assert hsurf.Engine(fast_bytes).fast_coverage == DEFAULT_FAST_COVERAGE
    with pytest.raises(hsurf.InputError, match="fast_coverage = 2 must be at most"):
        hsurf.Engine(one, fast_coverage=2)


def test_batch_size_limits(model_bytes):
    assert hsurf.Engine(model_bytes, batch_size=2**20).batch_size == 2**20  # used as given
    with pytest.raises(hsurf.InputError, match="at most 1048576"):
        hsurf.Engine(model_bytes, batch_size=2**31 - 1)
    # A positive budget below one byte is still a budget: the smallest batch.
    assert hsurf.Engine(model_bytes, memory_budget_mb=1e-7).batch_size == 1


def test_huge_budget_is_accepted(model_bytes, sphere):
    engine = hsurf.Engine(model_bytes, memory_budget_mb=1e30)
    assert 1 <= engine.batch_size <= 4096
    assert np.isfinite(engine.estimate(sphere)).all()


def test_the_documented_limits_themselves_are_accepted(fast_bytes, sphere):
    """threads = 1024 and fast_smoothing(_min) = 1024 are allowed (1025 is refused above)."""
    assert len(hsurf.Cloud(sphere, threads=1024)) == len(sphere)
    engine = hsurf.Engine(fast_bytes, mode="fast", threads=1024, fast_smoothing=1024,
                          fast_smoothing_min=1024)
    assert (engine.threads, engine.fast_smoothing, engine.fast_smoothing_min) == (1024, 1024,
                                                                                  1024)


def test_the_memory_budget_sizes_the_batch(model_bytes):
    """A budget in MiB: the batch grows with it (this tiny model reaches its cap of 256
    patches by 1 MiB), and each patch is given at least its own float32 coordinates."""
    budgets = (0.01, 0.1, 1.0)
    sizes = [hsurf.Engine(model_bytes, memory_budget_mb=mb).batch_size for mb in budgets]
    assert sizes[0] < sizes[1] < sizes[2], sizes
    for mb, size in zip(budgets, sizes, strict=True):
        assert size == 1 or mb * 2**20 / size >= P * 3 * 4, (mb, size)
        assert size * P * 3 * 4 <= mb * 2**20, (mb, size)


def test_pca_normals_default_k_is_32(sphere):
    np.testing.assert_array_equal(hsurf.pca_normals(sphere), hsurf.pca_normals(sphere, k=32))
    assert not np.array_equal(hsurf.pca_normals(sphere), hsurf.pca_normals(sphere, k=16))


@pytest.mark.parametrize("threads", [0, -1, 1025, 1.5, "4"])
def test_bad_thread_counts_for_clouds(threads, sphere):
    with pytest.raises(hsurf.InputError, match="threads"):
        hsurf.Cloud(sphere, threads=threads)
    with pytest.raises(hsurf.InputError, match="threads"):
        hsurf.pca_normals(sphere, threads=threads)


def test_bad_model_arguments():
    for bad in (3, ["model.onnx"], 2.5):
        with pytest.raises(hsurf.InputError, match="model must be"):
            hsurf.Engine(bad)


def test_run_patches_checks_its_input(engine):
    with pytest.raises(hsurf.InputError, match=f"\\(B, {P}, 3\\)"):
        engine.run_patches(np.zeros((2, P + 1, 3)))
    with pytest.raises(hsurf.InputError, match="float32"):
        engine.run_patches([["x"]])
    assert engine.run_patches(np.zeros((0, P, 3))).shape == (0, 3)
    out = engine.run_patches(np.full((2, P, 3), np.nan))  # raw output: the model's business
    assert out.shape == (2, 3)


# --- model files --------------------------------------------------------------------------


def _model(inputs, outputs, nodes, metadata=None, inits=()):
    graph = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(P)} if metadata is None else metadata
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return model.SerializeToString()


def _tensor(name, elem, shape):
    return helper.make_tensor_value_info(name, elem, shape)


def _sum_nodes(source="patches", out="normals"):
    return [helper.make_node("ReduceSum", [source, "axes"], [out], keepdims=0)]


AXES = numpy_helper.from_array(np.array([1], dtype=np.int64), "axes")


def test_model_paths_that_are_not_files_are_named(tmp_path):
    with pytest.raises(hsurf.ModelError, match="is a folder, not an ONNX file"):
        hsurf.Engine(tmp_path)
    with pytest.raises(hsurf.ModelError, match="model file not found"):
        hsurf.Engine(tmp_path / "absent.onnx")
    loop = tmp_path / "loop.onnx"
    loop.symlink_to(loop)
    with pytest.raises(hsurf.ModelError, match="loop.onnx: Too many levels of symbolic links"):
        hsurf.Engine(loop)
    with pytest.raises(hsurf.ModelError, match="not a regular file"):
        hsurf.Engine("/dev/null")


def test_a_model_path_that_is_not_utf8_loads(tmp_path, model_bytes):
    path = tmp_path / os.fsdecode(b"model\xff.onnx")  # a legal Linux file name
    path.write_bytes(model_bytes)
    assert hsurf.Engine(path).patch_size == P
    path.write_bytes(b"not onnx")
    with pytest.raises(hsurf.ModelError, match="model\ufffd.onnx"):  # named, leniently
        hsurf.Engine(path)


def test_metadata_that_is_not_utf8_is_named_or_shown(tmp_path):
    def with_meta(key: str, value: bytes) -> bytes:
        model = onnx.load_from_string(constant_normal_model(P))
        entry = next((e for e in model.metadata_props if e.key == key), None)
        if entry is None:
            entry = model.metadata_props.add()
            entry.key = key
        # protobuf refuses such str values: edit the serialised bytes instead.
        entry.value = "@" * len(value)
        return model.SerializeToString().replace(b"@" * len(value), value)

    with pytest.raises(hsurf.ModelError, match="format '\ufffd\ufffd' is not supported"):
        hsurf.Engine(with_meta("hsurf.format", b"\xff\xfe"))
    engine = hsurf.Engine(with_meta("hsurf.model_name", b"caf\xe9"))
    assert engine.metadata["hsurf.model_name"] == "caf\ufffd"


def test_a_point_head_that_is_not_a_tensor_is_refused():
    """It crashed the process (SIGSEGV) at load before."""
    nodes = [*_sum_nodes(), helper.make_node("SequenceConstruct", ["normals"], ["point_normals"])]
    data = _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3])],
                  [_tensor("normals", TensorProto.FLOAT, ["b", 3]),
                   helper.make_tensor_sequence_value_info("point_normals", TensorProto.FLOAT,
                                                          None)],
                  nodes, inits=[AXES],
                  metadata={"hsurf.format": "1", "hsurf.patch_size": str(P),
                            "hsurf.point_normals": "4"})
    code = ("import sys, hsurf\n"
            "try:\n    hsurf.Engine(sys.stdin.buffer.read())\n"
            "except hsurf.ModelError as e:\n    print(e)\n")
    done = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    assert "model output 'point_normals' is not a tensor" in done.stdout.decode()


def test_model_from_bytearray_and_memoryview(model_bytes):
    assert hsurf.Engine(bytearray(model_bytes)).patch_size == P
    assert hsurf.Engine(memoryview(model_bytes)).patch_size == P


def test_truncated_at_many_points(model_bytes):
    for length in sorted({1, 2, 8, 16, 64, *range(0, len(model_bytes), 37),
                          len(model_bytes) - 1}):
        data = model_bytes[:length]
        try:
            engine = hsurf.Engine(data, threads=1)
        except hsurf.ModelError:
            continue
        # A cut inside the trailing metadata can leave a complete, valid model.
        assert engine.patch_size == P


def test_random_bytes_are_not_a_model():
    gen = np.random.default_rng(0)
    for size in (1, 10, 1000, 100_000):
        with pytest.raises(hsurf.ModelError):
            hsurf.Engine(gen.integers(0, 256, size, dtype=np.uint8).tobytes())
    with pytest.raises(hsurf.ModelError):
        hsurf.Engine(b"\x00" * 4096)


@pytest.mark.parametrize("data, message", [
    (lambda: _model([_tensor("patches", TensorProto.DOUBLE, ["b", P, 3])],
                    [_tensor("normals", TensorProto.DOUBLE, ["b", 3])], _sum_nodes(),
                    inits=[AXES]), "must be float32"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, ["b", P * 3])],
                    [_tensor("normals", TensorProto.FLOAT, ["b"])], _sum_nodes(),
                    inits=[AXES]), "has shape \\[\\?, 48\\]"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, [4, P, 3])],
                    [_tensor("normals", TensorProto.FLOAT, [4, 3])], _sum_nodes(),
                    inits=[AXES]), "dynamic batch"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, [0, P, 3])],
                    [_tensor("normals", TensorProto.FLOAT, [0, 3])], _sum_nodes(),
                    inits=[AXES]), "dynamic batch"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 4])],
                    [_tensor("normals", TensorProto.FLOAT, ["b", 4])], _sum_nodes(),
                    inits=[AXES]), "\\[batch, 16, 3\\]"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3]),
                     _tensor("extra", TensorProto.FLOAT, ["b", 3])],
                    [_tensor("normals", TensorProto.FLOAT, ["b", 3])],
                    [helper.make_node("ReduceSum", ["patches", "axes"], ["s"], keepdims=0),
                     helper.make_node("Add", ["s", "extra"], ["normals"])],
                    inits=[AXES]), "only 'patches'"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3])],
                    [_tensor("normals", TensorProto.FLOAT, ["b", P, 3])],
                    [helper.make_node("Identity", ["patches"], ["normals"])]),
     "'normals' has shape"),
    (lambda: _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3])],
                    [_tensor("normals", TensorProto.INT64, ["b", 3])],
                    [helper.make_node("ReduceSum", ["patches", "axes"], ["s"], keepdims=0),
                     helper.make_node("Cast", ["s"], ["normals"], to=TensorProto.INT64)],
                    inits=[AXES]), "'normals' must be float32"),
])
def test_other_signatures(data, message):
    with pytest.raises(hsurf.ModelError, match=message):
        hsurf.Engine(data())


def test_a_model_with_external_data_is_refused_wherever_it_is_run(tmp_path, monkeypatch):
    """Weights in external data files would be looked for relative to the working directory
    (the engine builds the session from bytes): refused, saying why, from any folder."""
    onnx = pytest.importorskip("onnx")
    from hsurf.models import default_model_path

    for name, data in (("tiny", constant_normal_model(P)),  # fails in shape inference
                       ("shipped", default_model_path().read_bytes())):  # fails on its data
        path = tmp_path / f"{name}.onnx"
        onnx.save(onnx.load_from_string(data), str(path), save_as_external_data=True,
                  all_tensors_to_one_file=True, location=f"{name}.data", size_threshold=0)
        assert (tmp_path / f"{name}.data").is_file()
        for folder in (tmp_path.parent, tmp_path):  # elsewhere, and beside its data file
            monkeypatch.chdir(folder)
            with pytest.raises(hsurf.ModelError, match=f"{name}.onnx: the model keeps weights "
                               "in external data files, which hsurf does not load"):
                hsurf.Engine(path)
        with pytest.raises(hsurf.ModelError, match="external data files"):
            hsurf.Engine(path.read_bytes())


def test_the_word_external_in_another_load_error_is_not_taken_for_external_data():
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    proto = onnx.load_from_string(constant_normal_model(32, point_normals=8))
    for i, init in enumerate(proto.graph.initializer):
        if init.name == "zero":  # float -> int64: Mul(float, int64) is a type error
            proto.graph.initializer[i].CopyFrom(numpy_helper.from_array(
                numpy_helper.to_array(init).astype(np.int64), "zero"))
    proto.graph.node[1].name = "external_mul"
    with pytest.raises(hsurf.ModelError, match="not a loadable ONNX model.*external_mul"):
        hsurf.Engine(proto.SerializeToString())


@pytest.mark.parametrize("meta, message", [
    ({"hsurf.format": "", "hsurf.patch_size": str(P)}, "format '' is not supported"),
    ({"hsurf.format": "1.0", "hsurf.patch_size": str(P)}, "format '1.0'"),
    ({"hsurf.format": "1", "hsurf.patch_size": ""}, "not an integer"),
    ({"hsurf.format": "1", "hsurf.patch_size": "16.0"}, "not an integer"),
    ({"hsurf.format": "1", "hsurf.patch_size": "16 points"}, "not an integer"),
    ({"hsurf.format": "1", "hsurf.patch_size": "99999999999999"}, "99999999999999 is out of"),
    ({"hsurf.format": "1", "hsurf.patch_size": " 16"}, "not an integer"),
    ({"hsurf.format": "1", "hsurf.patch_size": "+16"}, "not an integer"),
    ({"hsurf.format": "1", "hsurf.patch_size": "1"}, "out of range"),
    ({"hsurf.format": "1", "hsurf.patch_size": "-16"}, "out of range"),
    ({"hsurf.format": "1", "hsurf.patch_size": "100001"}, "out of range"),
    ({"hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.bytes_per_patch": "lots"},
     "bytes_per_patch"),
    ({"hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.bytes_per_patch": "-1"},
     "bytes_per_patch"),
    ({"hsurf.format": "1", "hsurf.patch_size": str(P),
      "hsurf.bytes_per_patch": "9223372036854775807"}, "bytes_per_patch"),
    ({"hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.point_normals": "4"},
     "no output 'point_normals'"),
])
def test_bad_metadata_values(meta, message):
    with pytest.raises(hsurf.ModelError, match=message):
        hsurf.Engine(constant_normal_model(P, metadata=meta))


@pytest.mark.parametrize("value", ["0", str(P + 1), "x", "8 ", "-4", "99999999999"])
def test_bad_point_normals_metadata(value):
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.point_normals": value}
    with pytest.raises(hsurf.ModelError, match="point_normals"):
        hsurf.Engine(constant_normal_model(P, point_normals=M, metadata=meta))


def test_point_head_without_metadata():
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(P)}
    with pytest.raises(hsurf.ModelError, match="no 'hsurf.point_normals' metadata"):
        hsurf.Engine(constant_normal_model(P, point_normals=M, metadata=meta))


def test_zero_bytes_per_patch_falls_back_to_the_default(sphere):
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.bytes_per_patch": "0"}
    engine = hsurf.Engine(constant_normal_model(P, metadata=meta))
    assert engine.batch_size >= 1 and np.isfinite(engine.estimate(sphere)).all()


@pytest.mark.parametrize("normal", [(np.nan, 0.0, 1.0), (0.0, 0.0, 0.0), (np.inf, 0.0, 0.0)])
def test_model_returning_no_usable_vector_gives_nan_rows(normal, sphere):
    per_point = hsurf.Engine(constant_normal_model(P, normal=normal))
    assert np.isnan(per_point.estimate(sphere)).all()
    fast = hsurf.Engine(constant_normal_model(P, normal=normal, point_normals=M), mode="fast")
    assert np.isnan(fast.estimate(sphere)).all()


@pytest.mark.parametrize("length", [1e-10, 1e19, 1e30, 3e38])
def test_any_output_length_gives_the_unit_normal_in_both_modes(length, sphere):
    """The contract takes vectors of any length: fast mode squared them in float32, which
    overflows beyond about 1.8e19 (every row came back NaN)."""
    model = constant_normal_model(P, normal=(0.0, 0.0, length), point_normals=M)
    for mode in ("per-point", "fast"):
        unit = hsurf.Engine(constant_normal_model(P, point_normals=M), mode=mode)
        got = hsurf.Engine(model, mode=mode).estimate(sphere)
        agree = np.abs(np.sum(got * unit.estimate(sphere), axis=1))  # signs are free
        assert agree.min() > 1 - 1e-5, mode


def test_model_returning_the_wrong_batch_is_an_inference_error(sphere):
    data = _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3])],
                  [_tensor("normals", TensorProto.FLOAT, ["one", 3])],
                  [helper.make_node("ReduceSum", ["patches", "axis0"], ["one"], keepdims=1),
                   helper.make_node("ReduceSum", ["one", "axes"], ["normals"], keepdims=0)],
                  inits=[numpy_helper.from_array(np.array([0], dtype=np.int64), "axis0"),
                         AXES])
    engine = hsurf.Engine(data)
    with pytest.raises(hsurf.InferenceError, match="returned 'normals' of shape"):
        engine.estimate(sphere)


def test_model_failing_at_run_time_is_an_inference_error(sphere):
    shape = numpy_helper.from_array(np.array([-1, 5], dtype=np.int64), "shape")
    data = _model([_tensor("patches", TensorProto.FLOAT, ["b", P, 3])],
                  [_tensor("normals", TensorProto.FLOAT, ["b", 3])],
                  [helper.make_node("Reshape", ["patches", "shape"], ["flat"]),
                   helper.make_node("Slice", ["flat", "s0", "s3", "s1"], ["normals"])],
                  inits=[shape, numpy_helper.from_array(np.array([0], np.int64), "s0"),
                         numpy_helper.from_array(np.array([3], np.int64), "s3"),
                         numpy_helper.from_array(np.array([1], np.int64), "s1")])
    engine = hsurf.Engine(data)
    with pytest.raises(hsurf.InferenceError, match="ONNX Runtime failed"):
        engine.estimate(sphere[:P + 1])  # 17 * 48 values: not a multiple of 5


# --- the native module called directly ----------------------------------------------------


@pytest.fixture(scope="module")
def native():
    hsurf.engine.ensure_runtime()
    points = np.random.default_rng(0).normal(size=(200, 3))
    model = _engine.Model.from_bytes(constant_normal_model(P, point_normals=M))
    return {"cloud": _engine.Cloud(points), "model": model, "engine": _engine.Engine(model)}


Q = np.arange(3, dtype=np.int64)


@pytest.mark.parametrize("call, message", [
    (lambda n: n["cloud"].knn(Q, 201), "k = 201"),
    (lambda n: n["cloud"].knn(Q, -1), "k = -1"),
    (lambda n: n["cloud"].knn(np.arange(10**5) % 200, 2**31 - 1), "k = 2147483647"),
    (lambda n: n["cloud"].knn(Q, 3, threads=0), "threads"),
    (lambda n: n["cloud"].knn(Q, 3, threads=-4), "threads"),
    (lambda n: n["cloud"].knn(Q, 3, threads=100_000), "threads"),
    (lambda n: n["cloud"].knn(np.array([200]), 3), "out of range"),
    (lambda n: n["cloud"].knn(np.array([-1]), 3), "out of range"),
    (lambda n: n["cloud"].knn(np.array([2**63 + 1], np.uint64), 3), "out of range"),
    (lambda n: n["cloud"].knn(np.zeros((2, 2), np.int64), 3), "one-dimensional"),
    (lambda n: n["cloud"].knn(np.array([True]), 3), "integers"),
    (lambda n: n["cloud"].knn(np.array([0.0]), 3), "integers"),
    (lambda n: n["cloud"].knn([0, 1], 3), "numpy array"),
    (lambda n: n["cloud"].patches(Q, 0), "patch_size = 0"),
    (lambda n: n["cloud"].patches(Q, 1), "patch_size = 1"),
    (lambda n: n["cloud"].patches(Q, -7), "patch_size = -7"),
    (lambda n: n["cloud"].patches(Q, 2**31 - 1, return_neighbors=True), "patch_size"),
    (lambda n: n["cloud"].patches(Q, 8, threads=0), "threads"),
    (lambda n: n["cloud"].patches(np.array([10**12]), 8), "out of range"),
    (lambda n: _engine.Cloud(np.zeros((5, 3), np.int32)), "float32 or float64"),
    (lambda n: _engine.Cloud(np.zeros((5, 3), ">f8")), "native byte order"),
    (lambda n: _engine.Cloud(np.zeros((5, 2))), "shape"),
    (lambda n: _engine.Cloud(np.zeros((5, 3)), threads=0), "threads"),
    (lambda n: _engine.Model.from_bytes(constant_normal_model(P), threads=0), "threads"),
    (lambda n: _engine.Model.from_bytes(constant_normal_model(P), threads=5000), "threads"),
    (lambda n: _engine.Model.from_bytes(constant_normal_model(P), device="tpu"), "device"),
    (lambda n: _engine.Engine(None), "needs a model"),
    (lambda n: _engine.Engine(n["model"], threads=0), "threads"),
    (lambda n: _engine.Engine(n["model"], batch_size=-1), "batch size"),
    (lambda n: _engine.Engine(n["model"], memory_budget=0), "budget"),
    (lambda n: n["engine"].estimate(None), "not None"),
    (lambda n: n["engine"].estimate_fast(None), "not None"),
    (lambda n: n["engine"].estimate(n["cloud"], np.array([200])), "out of range"),
    (lambda n: n["engine"].estimate(n["cloud"], np.zeros((2, 2), np.int64)), "one-dim"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], np.array([10**9])), "out of range"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], np.array([-10**9])), "out of range"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], coverage=0), "coverage = 0"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], coverage=2**31 - 1), "coverage"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], reach_fraction=float("nan")), "reach"),
    (lambda n: n["engine"].estimate_fast(n["cloud"], reach_fraction=0.0), "reach"),
    (lambda n: n["model"].run(np.zeros((2, P - 1, 3), np.float32)), "shape"),
    (lambda n: n["model"].run(np.zeros((2, P), np.float32)), "shape"),
])
def test_native_calls_check_their_arguments(native, call, message):
    with pytest.raises(hsurf.InputError, match=message):
        call(native)


def test_native_calls_with_foreign_python_types_raise_type_error(native):
    with pytest.raises(TypeError):
        native["cloud"].knn(Q, "3")
    with pytest.raises(TypeError):
        native["cloud"].knn(Q, 2**40)
    with pytest.raises(TypeError):
        native["model"].run(np.zeros((2, P, 3)))  # float64: no silent narrowing
    with pytest.raises(TypeError):
        _engine.Engine("model.onnx")
    with pytest.raises(hsurf.ModelError, match="empty"):
        _engine.Model.from_bytes(b"", threads=1)


def test_native_calls_accept_any_integer_queries(native):
    cloud = native["cloud"]
    base = cloud.knn(np.array([4, 9, 4]), 3)[0]
    for q in (np.array([4, 9, 4], np.int32), np.array([4, 9, 4], np.uint8),
              np.array([4, 0, 9, 0, 4])[::2], np.array([4, 9, 4], np.uint64)):
        np.testing.assert_array_equal(cloud.knn(q, 3)[0], base)
