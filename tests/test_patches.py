"""The patch function against a straightforward numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf

from reference import reference_patch


def wavy_surface(n: int, seed: int = 0) -> np.ndarray:
    gen = np.random.default_rng(seed)
    xy = gen.uniform(-1, 1, size=(n, 2))
    z = 0.2 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1]) + 0.01 * gen.normal(size=n)
    return np.column_stack([xy, z])


def test_patches_equal_numpy_reference():
    points = wavy_surface(5000)
    queries = np.arange(0, 5000, 97)
    patches, rot, scale, nbr = hsurf.extract_patches(points, queries, 200, return_neighbors=True)
    assert patches.shape == (len(queries), 200, 3) and patches.dtype == np.float32
    assert rot.shape == (len(queries), 3, 3) and scale.shape == (len(queries),)
    for b, q in enumerate(queries):
        ref_patch, ref_rot, ref_scale = reference_patch(points, nbr[b], q)
        np.testing.assert_allclose(scale[b], ref_scale, rtol=1e-5)
        np.testing.assert_allclose(rot[b], ref_rot, atol=2e-5)
        np.testing.assert_allclose(patches[b], ref_patch, atol=2e-5)


def test_rotations_orthonormal_det_plus_one():
    points = wavy_surface(3000, seed=1)
    _, rot, _ = hsurf.extract_patches(points, np.arange(0, 3000, 7), 64)
    eye = np.einsum("bji,bjk->bik", rot, rot)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)


def test_patch_is_sorted_unit_ball_with_query_first():
    points = wavy_surface(2000, seed=2)
    patches, _, _, nbr = hsurf.extract_patches(points, [10, 20], 100, return_neighbors=True)
    norms = np.linalg.norm(patches, axis=2)
    assert (nbr[:, 0] == [10, 20]).all()
    np.testing.assert_allclose(norms[:, 0], 0.0, atol=1e-7)
    np.testing.assert_allclose(norms.max(axis=1), 1.0, rtol=1e-5)
    assert (np.diff(norms, axis=1) >= -1e-6).all()


def test_world_frame_recovered_from_patch():
    points = wavy_surface(2000, seed=3)
    patches, rot, scale, nbr = hsurf.extract_patches(points, [5], 50, return_neighbors=True)
    world = patches[0] @ rot[0].T * scale[0] + points[5]
    np.testing.assert_allclose(world, points[nbr[0]], atol=1e-5)


def test_patches_do_not_depend_on_threads_or_layout():
    points = wavy_surface(4000, seed=4)
    q = np.arange(0, 4000, 3)
    a = hsurf.extract_patches(points, q, 64, threads=1)
    b = hsurf.extract_patches(points, q, 64, threads=2)
    strided = np.zeros((4000, 6))
    strided[:, ::2] = points
    c = hsurf.extract_patches(strided[:, ::2], q, 64, threads=2)
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)


def test_coincident_points_give_zero_scale():
    points = np.ones((20, 3))
    patches, rot, scale = hsurf.extract_patches(points, [0, 5], 8)
    assert (scale == 0).all() and (patches == 0).all()
    np.testing.assert_array_equal(rot[0], np.eye(3))


def test_patch_size_must_fit_the_cloud():
    with pytest.raises(hsurf.InputError, match="patch_size"):
        hsurf.extract_patches(np.zeros((10, 3)), [0], 11)
