"""Tiled and out-of-core normals: tiled == untiled, LAS/LAZ output, atomicity, memory."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf
import hsurf.scene as scene
from hsurf.orient import orient_normals
from hsurf.scene import estimate_tiled, process_las

from conftest import shared_data
from reference import angle_deg

P = 32  # patch size of the contract model used here (its normals are the patches' PCA normals)
EPS32 = 2.0**-23


@pytest.fixture(scope="module")
def engine():
    pytest.importorskip("onnx")
    from hsurf.testing import constant_normal_model

    # A small batch keeps the engine's share of the small budgets used below.
    return hsurf.Engine(constant_normal_model(P), threads=2, memory_budget_mb=1)


def laspy_module():
    laspy = pytest.importorskip("laspy")
    return laspy


def read_las_xyz(path) -> np.ndarray:
    las = laspy_module().read(path)
    return np.stack([las.x, las.y, las.z], axis=1)


def read_kitti(path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


class NeighbourSpy:
    """Records, for every point the tiled runner estimates, the original indices of its patch."""

    def __init__(self, monkeypatch):
        self.sets: dict[int, np.ndarray] = {}
        self.runner = None
        original = scene._Runner._estimate
        spy = self

        def estimate(runner, cloud, pos, ids):
            spy.runner = runner
            nb, _ = cloud.knn(pos, runner.p)
            for q, row in zip(ids[pos], ids[nb], strict=True):
                assert int(q) not in spy.sets, "a point was estimated twice"
                spy.sets[int(q)] = np.sort(row)
            return original(runner, cloud, pos, ids)

        monkeypatch.setattr(scene._Runner, "_estimate", estimate)


def check_exact(points, tiled, reference, sets, max_share=1e-3):
    """The exactness contract, stated as what is asserted:

    1. every point was estimated once, from exactly the P points that are its P nearest in
       the whole cloud, except where the whole-cloud P-th and (P+1)-th distances tie within
       float32 rounding of local coordinates (4 ulp of the extent): such ties may resolve
       either way once coordinates are re-centred on another origin;
    2. NaN rows are the same;
    3. the unoriented angle to the untiled normal is < 0.01 deg for every point with the same
       patch, unless float32 rounding alone can move that normal further: coordinates
       rounded by delta (1 ulp of the extent) perturb the patch covariance by about
       2 delta r_P, which turns the normal by up to that over the gap between its two
       smallest eigenvalues (Davis-Kahan); such points must stay within 10 times that bound;
    4. with `max_share`: points of (1) and (3) together are under that share of the points,
       and the frame sign convention (which flips only at ties of the largest-magnitude
       component) agrees on >= 99.9 % of points.
    """
    n = len(points)
    assert len(sets) == n
    nb, d2 = hsurf.Cloud(points).knn(np.arange(n), P + 1)
    dist = np.sqrt(d2.astype(np.float64))
    extent = float(np.ptp(points, axis=0).max())
    same = np.array([np.array_equal(sets[q], np.sort(nb[q, :P])) for q in range(n)])
    assert np.all(dist[~same, P] - dist[~same, P - 1] <= 4 * EPS32 * extent), \
        "a patch differs without a float-rounding tie"

    nan_t, nan_r = np.isnan(tiled).any(axis=1), np.isnan(reference).any(axis=1)
    np.testing.assert_array_equal(nan_t, nan_r)
    angle = angle_deg(tiled, reference)
    off = np.flatnonzero(~nan_r & same & (angle >= 0.01))
    for q in off:
        patch = points[nb[q, :P]]
        ev = np.linalg.eigvalsh(np.cov((patch - patch.mean(axis=0)).T, bias=True))
        bound = np.degrees(2 * EPS32 * extent * dist[q, P - 1] / max(ev[1] - ev[0], 1e-300))
        assert angle[q] <= 10 * bound, f"point {q}: {angle[q]:.4f} deg, rounding bound {bound}"
    if max_share is not None:
        assert len(off) + np.count_nonzero(~same) < max_share * n
        signs = np.einsum("ij,ij->i", tiled[~nan_r], reference[~nan_r]) > 0
        assert np.mean(signs) >= 0.999


# --- in memory ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, tile_size",
    [("autzen", 120.0), ("autzen", None), ("kitti", 12.0)],
)
def test_tiled_equals_untiled_on_real_scans(engine, monkeypatch, name, tile_size):
    if name == "autzen":
        points = read_las_xyz(shared_data("las", "autzen_trim.las"))  # feet, state-plane
    else:
        points = read_kitti(shared_data("lidar", "kitti_000000_full.bin"))
    spy = NeighbourSpy(monkeypatch)
    calls = []
    tiled = estimate_tiled(engine, points, tile_size=tile_size, memory_budget_mb=3,
                           progress=lambda done, total: calls.append((done, total)))
    assert spy.runner.tiles_done >= 6  # really tiled
    assert calls[-1] == (len(points), len(points))
    reference = engine.estimate(points)
    check_exact(points, tiled, reference, spy.sets)


def test_one_tile_is_bitwise_the_untiled_run(engine):
    points = read_kitti(shared_data("lidar", "kitti_000001_full.bin"))[::4]
    np.testing.assert_array_equal(estimate_tiled(engine, points), engine.estimate(points))


def test_outliers_and_a_tight_budget_take_wider_and_streamed_regions(engine, monkeypatch):
    gen = np.random.default_rng(3)
    ground = np.column_stack([gen.uniform(0, 100, (12000, 2)), 0.05 * gen.normal(size=12000)])
    sky = np.column_stack([gen.uniform(0, 100, (40, 2)), gen.uniform(30, 80, 40)])  # sparse
    # A tilted disc of 5 cm radius holding 3,000 points: denser than any tile can be cut.
    r, t = 0.05 * np.sqrt(gen.random(3000)), gen.uniform(0, 2 * np.pi, 3000)
    disc = np.column_stack([r * np.cos(t), r * np.sin(t), 0.3 * r * np.cos(t)]) + [50, 50, 2]
    points = np.vstack([ground, sky, disc]) + [4.5e5, 5.2e6, 100.0]  # UTM-like offsets
    streamed, split = [], []
    solve_single, halves = scene._Runner._solve_single, scene._halves
    monkeypatch.setattr(scene._Runner, "_solve_single",
                        lambda self, *a: (streamed.append(1), solve_single(self, *a))[1])
    monkeypatch.setattr(scene, "_halves", lambda *a: (split.append(1), halves(*a))[1])
    spy = NeighbourSpy(monkeypatch)
    tiled = estimate_tiled(engine, points, memory_budget_mb=1)  # about 2,600 points a cloud
    assert spy.runner.recomputed >= 40 and streamed and split
    check_exact(points, tiled, engine.estimate(points), spy.sets, max_share=None)


@pytest.mark.parametrize("clump", ["copies", "rounded"])
def test_clumps_denser_than_the_budget_finish_and_stay_exact(engine, monkeypatch, clump):
    """4,000 copies of one point, or a clump of 6,000 points 1 mm wide rounded to 0.1 mm (many
    copies) beside one far outlier: regions narrowed to a margin of 0 and queries whose P
    nearest leave them out (ties go to lower indices) used to loop forever or fail."""
    import signal

    def hang(*_):
        raise TimeoutError("estimate_tiled did not finish in 120 s")

    gen = np.random.default_rng(3)
    ground = np.column_stack([gen.uniform(0, 100, (12000, 2)), 0.01 * gen.normal(size=12000)])
    if clump == "copies":
        points = np.vstack([ground, np.tile([[20.0, 70.0, 0.0]], (4000, 1))])
    else:
        dense = np.round(gen.normal(0, 0.001, (6000, 3)) + [50, 50, 0], 4)
        points = np.vstack([ground, dense, [[1e4, 1e4, 0.0]]])
    spy = NeighbourSpy(monkeypatch)
    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(120)
    try:
        tiled = estimate_tiled(engine, points, memory_budget_mb=1)  # about 2,600 points a cloud
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    check_exact(points, tiled, engine.estimate(points), spy.sets, max_share=None)


def test_estimate_tiled_input_checks(engine):
    assert estimate_tiled(engine, np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(hsurf.InputError, match="patch size"):
        estimate_tiled(engine, np.zeros((P - 1, 3)))
    for bad in (-1.0, float("inf"), float("nan"), "abc", True, 10**400):
        with pytest.raises(hsurf.InputError, match="tile_size must be a positive finite"):
            estimate_tiled(engine, np.random.default_rng(0).random((100, 3)), tile_size=bad)
    with pytest.raises(hsurf.InputError, match="more than"):  # not silently coarsened
        estimate_tiled(engine, np.random.default_rng(0).random((100, 3)) * 1000,
                       tile_size=0.1)


# --- out of core: LAS / LAZ --------------------------------------------------------------


def assert_same_points(laspy, original, written):
    a, b = laspy.read(original), laspy.read(written)
    assert b.header.point_count == a.header.point_count
    np.testing.assert_array_equal(b.header.scales, a.header.scales)
    np.testing.assert_array_equal(b.header.offsets, a.header.offsets)
    assert b.header.point_format.id == a.header.point_format.id
    for name in a.point_format.dimension_names:  # raw X, Y, Z and every other dimension
        np.testing.assert_array_equal(np.asarray(b[name]), np.asarray(a[name]), err_msg=name)
    for name in scene.NORMAL_DIMENSIONS:
        assert b.point_format.dimension_by_name(name).dtype == np.float32
    kept = {(v.user_id, v.record_id) for v in b.header.vlrs}
    assert {(v.user_id, v.record_id) for v in a.header.vlrs} <= kept
    return a, b, np.stack([b[name] for name in scene.NORMAL_DIMENSIONS], axis=1)


def test_las_out_of_core_keeps_every_dimension_and_equals_in_memory(engine, tmp_path,
                                                                    monkeypatch):
    laspy = laspy_module()
    src = shared_data("las", "autzen_trim.las")
    out = tmp_path / "autzen_normals.las"
    spy = NeighbourSpy(monkeypatch)
    calls = []
    summary = process_las(src, out, engine, memory_budget_mb=8, chunk_points=25_000,
                          progress=lambda done, total: calls.append(done))
    assert summary.points == 110_000 and summary.tiles >= 10
    assert summary.recomputed == spy.runner.recomputed
    assert calls[-1] == 110_000
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no temporary files left
    a, _, normals = assert_same_points(laspy, src, out)
    points = np.stack([a.x, a.y, a.z], axis=1)
    check_exact(points, normals, engine.estimate(points), spy.sets)


def test_progress_moves_within_a_tile(engine, tmp_path):
    """A file of one tile (110k points) reports progress while its tile runs, not only when
    the tile is done."""
    src = shared_data("las", "autzen_trim.las")
    calls = []
    summary = process_las(src, tmp_path / "o.las", engine,
                          progress=lambda done, total: calls.append((done, total)))
    assert summary.tiles == 1
    done = [d for d, _ in calls]
    assert {t for _, t in calls} == {summary.points} and done[-1] == summary.points
    assert done == sorted(done) and any(0 < d < summary.points for d in done), done[:20]


def test_a_file_with_normals_gets_them_replaced_not_added(engine, tmp_path):
    """Run on its own output: NormalX/Y/Z are overwritten in place (no second set)."""
    laspy = laspy_module()
    first = tmp_path / "a.las"
    process_las(shared_data("las", "vegetation_1_3.las"), first, engine)
    las = laspy.read(first)
    las.NormalX = np.full(len(las.points), 5.0, dtype=np.float32)  # not a normal: replaced
    las.write(tmp_path / "a5.las")
    process_las(tmp_path / "a5.las", tmp_path / "b.las", engine)
    again = laspy.read(tmp_path / "b.las")
    names = list(again.point_format.dimension_names)
    assert [names.count(d) for d in scene.NORMAL_DIMENSIONS] == [1, 1, 1]
    assert again.header.point_format.size == las.header.point_format.size
    for name in scene.NORMAL_DIMENSIONS:  # the same points: the same normals as the first run
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(laspy.read(first)[name]))


def test_laz_in_laz_out_with_viewpoint(engine, tmp_path):
    laspy = laspy_module()
    if not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend: pip install 'laspy[lazrs]'")
    full = laspy.read(shared_data("las", "lone-star.laz"))
    small = laspy.LasData(full.header)
    small.points = full.points[::10].copy()  # 52k of 518k points, to keep the test fast
    src = tmp_path / "lone_star_small.laz"
    small.write(src)
    out = tmp_path / "lone_star_normals.laz"
    viewpoint = np.array([515_380.0, 4_918_350.0, 2_500.0])  # above the scene, UTM metres
    process_las(src, out, engine, memory_budget_mb=8, orient="viewpoint", viewpoint=viewpoint)
    assert laspy.read(out).header.are_points_compressed
    a, _, normals = assert_same_points(laspy, src, out)
    points = np.stack([a.x, a.y, a.z], axis=1)
    finite = np.isfinite(normals).all(axis=1)
    assert finite.mean() > 0.99
    facing = np.einsum("ij,ij->i", normals[finite].astype(np.float64), viewpoint - points[finite])
    assert np.all(facing >= 0)
    angle = angle_deg(normals, engine.estimate(points))
    assert np.mean(angle[finite] < 0.01) > 0.999


def test_las_14_keeps_extended_vlrs(engine, tmp_path):
    laspy = laspy_module()
    src = shared_data("las", "simple1_4.las")
    out = tmp_path / "simple1_4_normals.las"
    process_las(src, out, engine, memory_budget_mb=8)
    a, b, _ = assert_same_points(laspy, src, out)
    assert [v.record_id for v in b.header.evlrs] == [v.record_id for v in a.header.evlrs]


def test_mst_orientation_out_of_core_equals_orient_normals(engine, tmp_path):
    laspy = laspy_module()
    src = shared_data("las", "vegetation_1_3.las")  # LAS 1.3, 10,683 points
    plain, oriented = tmp_path / "plain.las", tmp_path / "mst.las"
    process_las(src, plain, engine, memory_budget_mb=128)
    process_las(src, oriented, engine, memory_budget_mb=128, orient="mst")
    _, _, normals = assert_same_points(laspy, src, plain)
    a, _, got = assert_same_points(laspy, src, oriented)
    expected = orient_normals(np.stack([a.x, a.y, a.z], axis=1), normals, method="mst")
    np.testing.assert_array_equal(got, expected)
    with pytest.raises(hsurf.InputError, match="mst"):
        process_las(src, tmp_path / "refused.las", engine, memory_budget_mb=6, orient="mst")
    assert not (tmp_path / "refused.las").exists()


def test_failure_midway_leaves_no_output_and_no_temporary_files(engine, tmp_path, monkeypatch):
    laspy = laspy_module()
    src = shared_data("las", "autzen_trim.las")
    out = tmp_path / "out.las"
    out.write_bytes(b"previous contents")
    calls = []
    original = scene._Runner._estimate

    def interrupted(self, *args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(self, *args)

    monkeypatch.setattr(scene._Runner, "_estimate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        process_las(src, out, engine, memory_budget_mb=8)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.las"]
    assert out.read_bytes() == b"previous contents"
    monkeypatch.undo()

    written = []
    write_points = laspy.LasWriter.write_points

    def failing_write(self, points):
        written.append(len(points))
        if len(written) == 2:
            raise OSError("disk full")
        return write_points(self, points)

    monkeypatch.setattr(laspy.LasWriter, "write_points", failing_write)
    fresh = tmp_path / "fresh.laz"
    with pytest.raises(OSError, match="disk full"):
        process_las(src, fresh, engine, memory_budget_mb=8, chunk_points=20_000)
    assert written and sorted(p.name for p in tmp_path.iterdir()) == ["out.las"]


def test_bad_arguments(engine, tmp_path):
    src = shared_data("las", "simple.las")
    with pytest.raises(hsurf.PointCloudFileError, match="no such file"):
        process_las(tmp_path / "missing.las", tmp_path / "o.las", engine)
    with pytest.raises(hsurf.PointCloudFileError, match="does not exist"):
        process_las(src, tmp_path / "nowhere" / "o.las", engine)
    with pytest.raises(hsurf.PointCloudFileError, match=".las or .laz"):
        process_las(src, tmp_path / "o.ply", engine)
    laspy = laspy_module()
    with pytest.MonkeyPatch.context() as patch:  # a broken install: laspy without lazrs
        patch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
        with pytest.raises(hsurf.MissingDependencyError, match="needs a LAZ backend"):
            process_las(src, tmp_path / "o.laz", engine)
    with pytest.raises(hsurf.InputError, match="orient"):
        process_las(src, tmp_path / "o.las", engine, orient="outward")
    with pytest.raises(hsurf.InputError, match="viewpoint"):
        process_las(src, tmp_path / "o.las", engine, orient="viewpoint",
                    viewpoint=(np.inf, 0, 0))
    for orient in (None, "mst"):  # a viewpoint is not silently ignored
        with pytest.raises(hsurf.InputError, match="viewpoint is only used"):
            process_las(src, tmp_path / "o.las", engine, orient=orient, viewpoint=(1, 2, 3))
    (tmp_path / "text.las").write_text("not a LAS file")
    with pytest.raises(hsurf.PointCloudFileError, match="not a readable LAS/LAZ file"):
        process_las(tmp_path / "text.las", tmp_path / "o.las", engine)
    from hsurf.testing import constant_normal_model

    # A model that declares 1 MiB of activations per patch: 64 patches a batch need 64 MiB.
    heavy = constant_normal_model(P, metadata={
        "hsurf.format": "1", "hsurf.patch_size": str(P), "hsurf.model_name": "heavy",
        "hsurf.bytes_per_patch": str(2**20)})
    big_batch = hsurf.Engine(heavy, threads=1, batch_size=64)
    with pytest.raises(hsurf.InputError, match="batch"):
        process_las(src, tmp_path / "o.las", big_batch, memory_budget_mb=16)
    for budget in (0, -1, float("nan"), float("inf"), "10", None):
        with pytest.raises(hsurf.InputError, match="memory_budget_mb must be a positive number"):
            process_las(src, tmp_path / "o.las", engine, memory_budget_mb=budget)
        with pytest.raises(hsurf.InputError, match="memory_budget_mb must be a positive number"):
            estimate_tiled(engine, np.zeros((100, 3)), memory_budget_mb=budget)
    with pytest.raises(hsurf.InputError, match="leaves nothing beside the read/write chunks"):
        process_las(src, tmp_path / "o.las", engine, memory_budget_mb=1)
    for chunk in (0, 100.5, "1000"):
        with pytest.raises(hsurf.InputError, match="chunk_points must be a positive integer"):
            process_las(src, tmp_path / "o.las", engine, chunk_points=chunk)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["text.las"]


def test_empty_las_gives_an_empty_copy(engine, tmp_path):
    laspy = laspy_module()
    src, out = tmp_path / "empty.las", tmp_path / "empty_normals.las"
    laspy.LasData(laspy.LasHeader(point_format=1, version="1.2")).write(src)
    assert process_las(src, out, engine).points == 0
    written = laspy.read(out)
    assert len(written.points) == 0
    assert set(scene.NORMAL_DIMENSIONS) <= set(written.point_format.dimension_names)
