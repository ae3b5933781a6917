"""orient_normals: viewpoint flips and MST propagation (Hoppe et al. 1992) on closed shapes."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf
from hsurf.orient import orient_normals

from conftest import noisy_sphere, shared_data

pytest.importorskip("scipy")


def random_flips(normals: np.ndarray, seed: int = 7) -> np.ndarray:
    signs = np.where(np.random.default_rng(seed).random(len(normals)) < 0.5, -1.0, 1.0)
    return (normals * signs[:, None]).astype(np.float32)


def outward_after_global_sign(oriented: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of rows agreeing in sign with `truth` once one global sign is chosen."""
    dots = np.einsum("ij,ij->i", oriented.astype(np.float64), truth.astype(np.float64))
    finite = np.isfinite(dots)
    return max(np.mean(dots[finite] > 0), np.mean(dots[finite] < 0))


def torus(n: int, big: float = 1.0, small: float = 0.35, seed: int = 3):
    """n points uniform by area on a torus around z, and their outward normals."""
    gen = np.random.default_rng(seed)
    u = gen.uniform(0, 2 * np.pi, 4 * n)
    v = gen.uniform(0, 2 * np.pi, 4 * n)
    keep = gen.random(4 * n) < (big + small * np.cos(v)) / (big + small)  # area weighting
    u, v = u[keep][:n], v[keep][:n]
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    centre = np.stack([big * np.cos(u), big * np.sin(u), np.zeros_like(u)], axis=1)
    return centre + small * normal, normal.astype(np.float32)


def box_surface(n: int, size=(1.0, 1.5, 0.7), seed: int = 5):
    """n points uniform by area on a box's surface, and the face normals."""
    gen = np.random.default_rng(seed)
    size = np.asarray(size)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = gen.choice(6, size=n, p=areas / areas.sum())
    axis, side = face // 2, face % 2
    pts = gen.random((n, 3)) * size
    pts[np.arange(n), axis] = side * size[axis]
    normal = np.zeros((n, 3), dtype=np.float32)
    normal[np.arange(n), axis] = np.where(side == 1, 1.0, -1.0)
    return pts - size / 2, normal


# --- viewpoint ---------------------------------------------------------------------------


def test_viewpoint_faces_the_given_point():
    pts, truth = noisy_sphere(5000, seed=1)
    centre = np.array([1e5, -2e5, 30.0])  # survey-sized offsets stay exact in float64
    pts = pts * 10 + centre
    flipped = random_flips(truth)
    out = orient_normals(pts, flipped, method="viewpoint", viewpoint=centre)
    assert out.dtype == np.float32 and out.shape == pts.shape
    assert np.all(np.einsum("ij,ij->i", out, truth) < 0)  # all face the centre: inward
    np.testing.assert_array_equal(np.abs(out), np.abs(flipped))  # only signs change
    assert not np.shares_memory(out, flipped)


def test_viewpoint_defaults_to_the_origin_and_keeps_nan_rows():
    pts = np.array([[0.0, 0.0, -2.0], [3.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    normals = np.array([[0, 0, -1], [1, 0, 0], [np.nan, np.nan, np.nan]], dtype=np.float32)
    out = orient_normals(pts, normals)
    np.testing.assert_array_equal(out[:2], [[0, 0, 1], [-1, 0, 0]])
    assert np.isnan(out[2]).all()


def test_one_viewpoint_per_point():
    """(N, 3) viewpoints: each normal faces its own sensor (two scanners on either side of a
    sphere see the outside from both, where one viewpoint would turn half of them inward)."""
    pts, truth = noisy_sphere(3000, seed=4)
    seen = np.abs(pts[:, 0]) > 0.25  # a scanner at x = +-5 sees the points with |x| > 0.2
    pts, truth = pts[seen][:2000], truth[seen][:2000]
    scanners = np.where(pts[:, :1] > 0, [[5.0, 0, 0]], [[-5.0, 0, 0]])
    out = orient_normals(pts, random_flips(truth), viewpoint=scanners)
    assert np.all(np.einsum("ij,ij->i", out, truth) > 0)  # outward everywhere
    single = orient_normals(pts, random_flips(truth), viewpoint=(5.0, 0, 0))
    assert np.mean(np.einsum("ij,ij->i", single, truth) > 0) < 0.8
    with pytest.raises(hsurf.InputError, match=r"must have shape \(2000, 3\), got \(1999, 3\)"):
        orient_normals(pts, truth, viewpoint=scanners[1:])
    scanners[7] = np.nan
    with pytest.raises(hsurf.InputError, match="viewpoints of 1 points are NaN .* row 7"):
        orient_normals(pts, truth, viewpoint=scanners)


def test_up_points_every_normal_upwards():
    pts, truth = noisy_sphere(500, seed=5)
    flipped = random_flips(truth)
    flipped[3] = np.nan
    out = orient_normals(pts, flipped, method="up")
    ok = np.isfinite(out).all(axis=1)
    assert np.all(out[ok, 2] >= 0) and np.isnan(out[3]).all()
    np.testing.assert_array_equal(np.abs(out[ok]), np.abs(flipped[ok]))
    with pytest.raises(hsurf.InputError, match="viewpoint is only used by method='viewpoint'"):
        orient_normals(pts, flipped, method="up", viewpoint=(0, 0, 1))


def test_up_in_every_path(tmp_path, pca_model_bytes):
    """--orient up / orient="up": in memory, LAS to LAS out of core, and tiles."""
    pytest.importorskip("laspy")
    from hsurf import cli
    from hsurf.distributed import process_tiles
    from hsurf.scene import process_las

    src = shared_data("las", "simple.las")
    model = tmp_path / "m.onnx"
    model.write_bytes(pca_model_bytes(16))
    folder = tmp_path / "tiles"
    folder.mkdir()
    (folder / "simple.las").write_bytes(src.read_bytes())
    assert cli.main(["normals", str(src), "-o", str(tmp_path / "mem.ply"), "--orient", "up",
                     "--model", str(model), "--quiet"]) == 0
    engine = hsurf.Engine(model, threads=1, memory_budget_mb=16)
    process_las(src, tmp_path / "out.las", engine, orient="up")
    process_tiles(folder, tmp_path / "tiles_out", model=model, workers=1, orient="up")
    results = [hsurf.read(path)[1]["normals"] for path in
               (tmp_path / "mem.ply", tmp_path / "out.las", tmp_path / "tiles_out" / "simple.las")]
    for normals in results:
        ok = np.isfinite(normals).all(axis=1)
        assert ok.mean() > 0.99 and np.all(normals[ok, 2] >= 0)
    np.testing.assert_allclose(results[1], results[0], atol=1e-5)
    np.testing.assert_allclose(results[2], results[1], atol=1e-5)
    with pytest.raises(hsurf.InputError, match="not orient='up'"):
        process_tiles(folder, tmp_path / "x", model=model, orient="up", viewpoint=(0, 0, 1))


def test_bad_arguments_are_input_errors():
    pts, normals = noisy_sphere(100)
    for bad in ((np.nan, 0, 0), (0, 0, np.inf)):  # NaN would flip nothing, silently
        with pytest.raises(hsurf.InputError, match="viewpoint"):
            orient_normals(pts, normals, viewpoint=bad)
    with pytest.raises(hsurf.InputError, match="method"):
        orient_normals(pts, normals, method="towards")
    with pytest.raises(hsurf.InputError, match="shape"):
        orient_normals(pts, normals[:50])
    with pytest.raises(hsurf.InputError, match="viewpoint"):
        orient_normals(pts, normals, viewpoint=(1, 2))
    with pytest.raises(hsurf.InputError, match="k must"):
        orient_normals(pts, normals, method="mst", k=0)
    # Values that are not real numbers are named, not a bare NumPy error or a warning.
    with pytest.raises(hsurf.InputError, match="viewpoint must be real numbers"):
        orient_normals(pts, normals, viewpoint="abc")
    from fractions import Fraction  # Python numbers still convert

    np.testing.assert_array_equal(orient_normals(pts, normals, viewpoint=[Fraction(1, 2), 0, 0]),
                                  orient_normals(pts, normals, viewpoint=[0.5, 0, 0]))
    with pytest.raises(hsurf.InputError, match="normals must be real numbers"):
        orient_normals(pts, normals.astype(np.complex64))
    with pytest.raises(hsurf.InputError, match="normals must be real numbers"):
        orient_normals(pts, normals.astype(str))
    with pytest.raises(hsurf.InputError, match="viewpoint must be real numbers"):
        orient_normals(pts, normals, viewpoint=np.full((len(pts), 3), "a"))
    infinite = normals.copy()
    infinite[[3, 9]] = np.inf
    with pytest.raises(hsurf.InputError, match="normals of 2 points are infinite .first: row 3"):
        orient_normals(pts, infinite)
    trajectory = hsurf.Trajectory([0.0, 1.0], [[0, 0, 0], [1, 0, 0]])
    with pytest.raises(hsurf.InputError, match="times must be real numbers"):
        orient_normals(pts, normals, viewpoint=trajectory, times=["t"] * len(pts))
    with pytest.raises(hsurf.InputError, match="trajectory times must be real numbers"):
        hsurf.Trajectory(["a", "b"], [[0, 0, 0], [1, 0, 0]])


# --- MST ---------------------------------------------------------------------------------


def test_mst_sphere_exact_normals():
    pts, truth = noisy_sphere(20000, seed=2, noise=0.002)
    out = orient_normals(pts, random_flips(truth), method="mst")
    assert outward_after_global_sign(out, truth) >= 0.99
    # The documented seed rule (farthest point, away from the centroid) makes it outward.
    assert np.mean(np.einsum("ij,ij->i", out, truth) > 0) >= 0.99


def test_mst_torus():
    pts, truth = torus(30000)
    out = orient_normals(pts, random_flips(truth), method="mst")
    assert outward_after_global_sign(out, truth) >= 0.99
    assert np.mean(np.einsum("ij,ij->i", out, truth) > 0) >= 0.99


def test_mst_box_with_estimated_normals():
    # Exact face normals are perpendicular across edges (no sign information there); estimated
    # normals turn smoothly around the edges, as in real use.
    pts, truth = box_surface(30000)
    estimated = hsurf.pca_normals(pts, k=16)
    out = orient_normals(pts, random_flips(estimated), method="mst", k=16)
    assert outward_after_global_sign(out, truth) >= 0.99


def test_mst_bunny():
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(shared_data("meshes", "stanford-bunny.obj"), force="mesh")
    pts, faces = trimesh.sample.sample_surface_even(mesh, 40000, seed=11)
    truth = mesh.face_normals[faces].astype(np.float32)
    out = orient_normals(pts, random_flips(truth), method="mst")
    assert outward_after_global_sign(out, truth) >= 0.99


def test_mst_orients_each_component_from_its_own_seed():
    a, na = noisy_sphere(8000, seed=4)
    b, nb = noisy_sphere(5000, seed=5)
    pts = np.vstack([a, 0.5 * b + [10.0, 0.0, 0.0]])  # two separate closed surfaces
    truth = np.vstack([na, nb])
    out = orient_normals(pts, random_flips(truth), method="mst")
    dots = np.einsum("ij,ij->i", out, truth)
    assert np.mean(dots[:8000] > 0) >= 0.99 and np.mean(dots[8000:] > 0) >= 0.99


def test_mst_open_surface_seed_points_up():
    gen = np.random.default_rng(8)
    xy = gen.uniform(-50, 50, (20000, 2))
    pts = np.column_stack([xy, 0.3 * np.sin(xy[:, 0] / 9.0)])  # gently rolling ground
    truth = hsurf.pca_normals(pts, k=16)
    truth *= np.sign(truth[:, 2:3])  # upward
    out = orient_normals(pts, random_flips(truth), method="mst")
    assert np.mean(out[:, 2] > 0) >= 0.99


def test_mst_nan_rows_stay_nan_and_do_not_break_propagation():
    pts, truth = noisy_sphere(20000, seed=6)
    normals = random_flips(truth)
    holes = np.random.default_rng(1).random(len(pts)) < 0.05
    normals[holes] = np.nan
    out = orient_normals(pts, normals, method="mst")
    assert np.isnan(out[holes]).all() and np.isfinite(out[~holes]).all()
    assert np.mean(np.einsum("ij,ij->i", out[~holes], truth[~holes]) > 0) >= 0.99


def test_mst_tiny_inputs():
    pts = np.array([[0.0, 0.0, 1.0]])
    out = orient_normals(pts, np.array([[0, 0, -1.0]]), method="mst")
    np.testing.assert_array_equal(out, [[0, 0, 1]])  # radial is undefined: up
    nan = np.full((3, 3), np.nan, dtype=np.float32)
    assert np.isnan(orient_normals(np.eye(3), nan, method="mst")).all()
