"""Orientation towards a moving sensor: a trajectory interpolated at each point's time."""

from __future__ import annotations

import numpy as np
import pytest

import hsurf
from hsurf import cli
from hsurf.errors import InputError, PointCloudFileError

from conftest import shared_data

laspy = pytest.importorskip("laspy")


def _drive(t0: float, t1: float, samples: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A sensor driving a curve 30 m above the scene: times and positions."""
    times = np.linspace(t0, t1, samples)
    s = (times - t0) / (t1 - t0)
    return times, np.column_stack([s * 1000, 300 * np.sin(3 * s), 30 + 5 * s])


def _expected_positions(times, samples_t, samples_p):
    """Linear interpolation written out: the two samples around each time, weighted."""
    i = np.clip(np.searchsorted(samples_t, times, side="right") - 1, 0, len(samples_t) - 2)
    w = (times - samples_t[i]) / (samples_t[i + 1] - samples_t[i])
    return samples_p[i] * (1 - w)[:, None] + samples_p[i + 1] * w[:, None]


def test_positions_are_interpolated_between_samples():
    times, positions = _drive(100.0, 200.0, samples=7)
    shuffled = np.random.default_rng(0).permutation(7)
    trajectory = hsurf.Trajectory(times[shuffled], positions[shuffled])  # sorted inside
    query = np.random.default_rng(1).uniform(100, 200, 500)
    query[:2] = [100.0, 200.0]  # both ends are inside the span
    np.testing.assert_allclose(trajectory.positions_at(query),
                               _expected_positions(query, times, positions), rtol=0, atol=1e-9)
    assert trajectory.span == (100.0, 200.0)
    assert "7 samples" in repr(trajectory)


def test_bad_trajectories_and_times():
    times, positions = _drive(0.0, 10.0)
    cases = {
        "at least 2 samples": (times[:1], positions[:1]),
        r"must have shape \(50, 3\), got \(49, 3\)": (times, positions[1:]),
        "finite": (np.where(np.arange(50) == 3, np.nan, times), positions),
        "repeat a time .first: 0.0.": (np.r_[0.0, times[:-1]], positions),
    }
    for message, (t, p) in cases.items():
        with pytest.raises(InputError, match=message):
            hsurf.Trajectory(t, p)
    trajectory = hsurf.Trajectory(times, positions)
    with pytest.raises(InputError, match=r"times -1.0 .. 5.0 reach beyond the trajectory's "
                                         r"0.0 .. 10.0"):
        trajectory.positions_at([-1.0, 5.0])
    with pytest.raises(InputError, match="1 point times are NaN"):
        trajectory.positions_at([np.nan, 5.0])
    with pytest.raises(InputError, match=r"times must have shape \(N,\)"):
        trajectory.positions_at(np.zeros((2, 2)))


def test_read_from_files(tmp_path):
    times, positions = _drive(5.0, 9.0)
    table = np.column_stack([positions, times])
    np.savetxt(tmp_path / "named.csv", table, fmt="%.17g", delimiter=",", header="x,y,z,time",
               comments="")
    np.savetxt(tmp_path / "plain.txt", table, fmt="%.17g")
    for name in ("named.csv", "plain.txt"):
        trajectory = hsurf.Trajectory.read(tmp_path / name)
        np.testing.assert_array_equal(trajectory.times, times)
        np.testing.assert_array_equal(trajectory.positions, positions)
    hsurf.write(tmp_path / "bare.xyz", positions)
    with pytest.raises(PointCloudFileError, match="bare.xyz: a trajectory file needs x, y, z "
                                                  "and a time column"):
        hsurf.Trajectory.read(tmp_path / "bare.xyz")
    wavy = positions + np.column_stack([np.zeros((50, 2)), np.sin(np.arange(50.0))])
    np.savetxt(tmp_path / "time_first.txt", np.column_stack([times, wavy]), fmt="%.17g")
    with pytest.raises(PointCloudFileError, match="time_first.txt: its first column increases "
                                                  r"throughout .* either could be the time"):
        hsurf.Trajectory.read(tmp_path / "time_first.txt")
    # A climbing platform's heights, which dip now and then: as ambiguous.
    climbing = np.column_stack([positions[:, :2], np.arange(50.0) + 3 * (np.arange(50) % 25 == 0)])
    np.savetxt(tmp_path / "climbing.txt", np.column_stack([times, climbing]), fmt="%.17g")
    with pytest.raises(PointCloudFileError, match="climbing.txt: .* either could be the time"):
        hsurf.Trajectory.read(tmp_path / "climbing.txt")
    # The fix the message suggests: a header naming the columns, time first.
    np.savetxt(tmp_path / "time_first.csv", np.column_stack([times, wavy]), fmt="%.17g",
               delimiter=",", header="time,x,y,z", comments="")
    trajectory = hsurf.Trajectory.read(tmp_path / "time_first.csv")
    np.testing.assert_array_equal(trajectory.times, times)
    np.testing.assert_array_equal(trajectory.positions, wavy)
    # x y z t of an eastbound drive (x increases) with a little disorder in its times is as
    # ambiguous without a header; with one, two rows swapped are sorted and a repeated time
    # is named.
    swapped = table.copy()
    swapped[[6, 7], 3] = swapped[[7, 6], 3]
    np.savetxt(tmp_path / "swapped.txt", swapped, fmt="%.17g")
    with pytest.raises(PointCloudFileError, match="swapped.txt: .* either could be the time"):
        hsurf.Trajectory.read(tmp_path / "swapped.txt")
    np.savetxt(tmp_path / "swapped.csv", swapped, fmt="%.17g", delimiter=",",
               header="x,y,z,time", comments="")
    trajectory = hsurf.Trajectory.read(tmp_path / "swapped.csv")
    np.testing.assert_array_equal(trajectory.times, times)
    np.testing.assert_array_equal(trajectory.positions[[0, 5, 8]], positions[[0, 5, 8]])
    repeated = table.copy()
    repeated[7, 3] = repeated[6, 3]
    np.savetxt(tmp_path / "repeated.csv", repeated, fmt="%.17g", delimiter=",",
               header="x,y,z,time", comments="")
    with pytest.raises(PointCloudFileError, match="repeated.csv: trajectory samples 1 times "
                                                  "repeat a time"):
        hsurf.Trajectory.read(tmp_path / "repeated.csv")
    # A drive that turns back (x not increasing throughout) with its times out of order is
    # not ambiguous: x y z t, sorted.
    back = swapped.copy()
    back[30:, 0] = back[30, 0] - (back[30:, 0] - back[30, 0])
    np.savetxt(tmp_path / "back.txt", back, fmt="%.17g")
    trajectory = hsurf.Trajectory.read(tmp_path / "back.txt")
    np.testing.assert_array_equal(trajectory.times, times)
    (tmp_path / "one.txt").write_text("1 2 3 4\n")
    with pytest.raises(PointCloudFileError, match="one.txt: a trajectory needs at least 2"):
        hsurf.Trajectory.read(tmp_path / "one.txt")


def test_orient_normals_faces_the_sensor_at_each_time():
    gen = np.random.default_rng(2)
    times, positions = _drive(0.0, 60.0)
    trajectory = hsurf.Trajectory(times, positions)
    n = 3000
    stamps = gen.uniform(0, 60, n)
    points = _expected_positions(stamps, times, positions) + gen.normal(size=(n, 3)) * 20
    normals = gen.normal(size=(n, 3)).astype(np.float32)
    out = hsurf.orient_normals(points, normals, viewpoint=trajectory, times=stamps)
    sensor = _expected_positions(stamps, times, positions)
    assert np.all(np.einsum("ij,ij->i", out, sensor - points) >= 0)
    np.testing.assert_array_equal(np.abs(out), np.abs(normals))
    fixed = hsurf.orient_normals(points, normals, viewpoint=positions[0])
    assert np.mean(np.sign(fixed) != np.sign(out)) > 0.1  # the sensor's motion matters here
    with pytest.raises(InputError, match="a Trajectory needs times"):
        hsurf.orient_normals(points, normals, viewpoint=trajectory)
    with pytest.raises(InputError, match="times go with a Trajectory"):
        hsurf.orient_normals(points, normals, viewpoint=positions[0], times=stamps)
    with pytest.raises(InputError, match=r"times must have shape \(3000,\)"):
        hsurf.orient_normals(points, normals, viewpoint=trajectory, times=stamps[1:])


def _trajectory_file(path, t0: float, t1: float):
    times, positions = _drive(t0, t1)
    positions = positions + [636000.0, 849000.0, 400.0]  # over simple.las
    np.savetxt(path, np.column_stack([positions, times]), fmt="%.17g", header="x y z gps_time",
               comments="")
    return hsurf.Trajectory(times, positions)


def _faces_the_sensor(out_path, trajectory) -> None:
    points, attributes = hsurf.read(out_path)
    sensor = trajectory.positions_at(attributes["gps_time"])
    normals = attributes["normals"]
    ok = np.isfinite(normals).all(axis=1)
    assert ok.mean() > 0.99
    assert np.all(np.einsum("ij,ij->i", normals[ok], sensor[ok] - points[ok]) >= 0)


def test_cli_las_to_las_and_to_ply(tmp_path, pca_model_bytes, capsys):
    src = shared_data("las", "simple.las")
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    trajectory = _trajectory_file(tmp_path / "sbet.txt", 245370.0, 249784.0)
    common = ["--model", str(tmp_path / "m.onnx"), "--quiet", "--trajectory",
              str(tmp_path / "sbet.txt")]
    for output in ("out.las", "out.ply"):  # out of core, and in memory
        assert cli.main(["normals", str(src), "-o", str(tmp_path / output), *common]) == 0
        _faces_the_sensor(tmp_path / output, trajectory)
    _, las = hsurf.read(tmp_path / "out.las")
    _, ply = hsurf.read(tmp_path / "out.ply")
    np.testing.assert_allclose(las["normals"], ply["normals"], atol=1e-5)


def test_cli_trajectory_errors(tmp_path, pca_model_bytes, capsys):
    src = shared_data("las", "simple.las")
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    _trajectory_file(tmp_path / "short.txt", 245400.0, 249000.0)  # does not cover the file
    base = ["normals", str(src), "--model", str(tmp_path / "m.onnx"), "--quiet"]
    cases = {
        ("-o", "a.las", "--trajectory", "short.txt"):
            "simple.las: times 245370.41706455982 .. 249783.16215837188 reach beyond",
        ("-o", "b.ply", "--trajectory", "short.txt"):
            "simple.las: times 245370.41706455982 .. 249783.16215837188 reach beyond",
        ("-o", "c.las", "--trajectory", "short.txt", "--viewpoint", "1,2,3"):
            "--viewpoint and --trajectory both give the sensor position",
        ("-o", "d.las", "--trajectory", "short.txt", "--orient", "mst"):
            "--trajectory is only used by --orient viewpoint, not --orient mst",
        ("-o", "e.las", "--trajectory", "missing.txt"): "missing.txt: no such file",
    }
    for extra, message in cases.items():
        argv = [*base, *[str(tmp_path / a) if a.endswith((".las", ".ply", ".txt")) else a
                         for a in extra]]
        assert cli.main(argv) == 2, extra
        assert message in capsys.readouterr().err, extra
    hsurf.write(tmp_path / "in.xyz", hsurf.read(src)[0])
    assert cli.main(["normals", str(tmp_path / "in.xyz"), "-o", str(tmp_path / "f.ply"),
                     "--model", str(tmp_path / "m.onnx"), "--trajectory",
                     str(tmp_path / "short.txt")]) == 2
    assert "in.xyz has no time per point" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.xyz", "m.onnx", "short.txt"]


def test_tiles_face_the_sensor_resume_and_fail_by_file(tmp_path, pca_model_bytes, capsys):
    """process_tiles with a trajectory (here through the CLI, on the local pool): every
    normal faces the sensor at its time; a re-run skips the outputs, a new trajectory redoes
    them; a file whose times the trajectory does not cover fails alone, with that message."""
    from hsurf.distributed import process_tiles

    folder = tmp_path / "tiles"
    folder.mkdir()
    for name in ("simple.las", "autzen_trim.las"):
        (folder / name).write_bytes(shared_data("las", name).read_bytes())
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    trajectory = _trajectory_file(tmp_path / "sbet.txt", 245370.0, 249784.0)
    out = tmp_path / "out"
    argv = ["normals", str(folder), "-o", str(out), "--model", str(tmp_path / "m.onnx"),
            "--workers", "1", "--quiet", "--trajectory", str(tmp_path / "sbet.txt")]
    assert cli.main(argv) == 0
    for name in ("simple.las", "autzen_trim.las"):
        _faces_the_sensor(out / name, trajectory)
    again = process_tiles(folder, out, model=tmp_path / "m.onnx", workers=1,
                          orient="viewpoint", viewpoint=trajectory)
    assert len(again.skipped) == 2 and not again.done
    autzen_only = hsurf.Trajectory(*_drive(245379.0, 245386.0))  # simple.las reaches beyond
    third = process_tiles(folder, out, model=tmp_path / "m.onnx", workers=1,
                          orient="viewpoint", viewpoint=autzen_only)
    assert [r.input.name for r in third.done] == ["autzen_trim.las"]
    (failure,) = third.failed
    assert failure.input.name == "simple.las" and failure.attempts == 1
    assert "simple.las: times 245370.41706455982 .. 249783.16215837188 reach beyond" in \
        failure.error, failure.error
    # Its output of the first run (under the other trajectory) is gone with its record.
    assert "the output of an earlier run, made with other inputs or options, was removed" in \
        failure.error
    assert not (out / "simple.las").exists()
    assert not (out / ".hsurf" / "done" / "simple.las.json").exists()
    _faces_the_sensor(out / "autzen_trim.las", autzen_only)
    plain = tmp_path / "plain"
    plain.mkdir()
    laspy.convert(laspy.read(folder / "simple.las"), point_format_id=2).write(plain / "p.las")
    with pytest.raises(InputError, match="1 input.s. have a point format without it: .*p.las"):
        process_tiles(plain, tmp_path / "out2", model=tmp_path / "m.onnx", workers=1,
                      orient="viewpoint", viewpoint=trajectory)
    assert not (tmp_path / "out2").exists()


def test_split_file_fails_before_estimation_and_keeps_its_cells(tmp_path, pca_model_bytes):
    """Each cell checks its points' times against the trajectory as its task reads them, so
    a file beyond the span fails before that cell's estimation, and its cells still queued
    are not run. Cells hold unoriented normals: a run with another trajectory keeps the
    cells that are done (their records untouched), and a covering one completes the file."""
    from hsurf.distributed import process_tiles

    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    src = shared_data("las", "autzen_trim.las")
    out = tmp_path / "out"
    parts = out / ".hsurf" / "parts" / "autzen_trim.las"
    options = {"model": tmp_path / "m.onnx", "workers": 1, "split_points": 30_000,
               "orient": "viewpoint"}
    times, positions = _drive(245380.0, 245386.0)  # the file starts at 245379.4
    first = process_tiles([src], out, viewpoint=hsurf.Trajectory(times, positions), **options)
    (failure,) = first.failed
    assert failure.input.name == "autzen_trim.las" and failure.attempts == 1
    assert failure.error.startswith("cell ") and "reach beyond the trajectory's" in \
        failure.error, failure.error
    assert "_gather" in failure.traceback and "_write_las" not in failure.traceback
    records = {p.name: p.stat().st_mtime_ns for p in parts.glob("*.json")}
    assert records  # the cells before the failing one
    shifted = hsurf.Trajectory(times, positions + 1.0)  # another trajectory, the same span
    second = process_tiles([src], out, viewpoint=shifted, **options)
    assert [f.error for f in second.failed] == [failure.error]
    for name, stamp in records.items():  # reused, not estimated again
        assert (parts / name).stat().st_mtime_ns == stamp
    covering = hsurf.Trajectory(*_drive(245379.0, 245386.0))
    third = process_tiles([src], out, viewpoint=covering, **options)
    (result,) = third.done
    assert result.cells >= 4 and len(records) < result.cells  # queued cells were skipped
    _faces_the_sensor(out / "autzen_trim.las", covering)


def test_nan_gps_time_is_refused_before_any_estimation(tmp_path, pca_model_bytes):
    from hsurf.scene import process_las

    data = laspy.read(shared_data("las", "simple.las"))
    data.gps_time[[5, 700]] = np.nan
    data.write(tmp_path / "nan.las")
    calls = []
    engine = hsurf.Engine(pca_model_bytes(16), threads=1, memory_budget_mb=16)
    with pytest.raises(InputError, match="nan.las: 2 points have a NaN or infinite gps_time"):
        process_las(tmp_path / "nan.las", tmp_path / "o.las", engine, orient="viewpoint",
                    viewpoint=hsurf.Trajectory(*_drive(245000.0, 250000.0)),
                    progress=lambda done, total: calls.append(done))
    assert not calls  # no point was estimated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.las"]


def test_process_las_needs_gps_time(tmp_path, pca_model_bytes):
    from hsurf.scene import process_las

    data = laspy.read(shared_data("las", "simple.las"))
    plain = laspy.convert(data, point_format_id=2)  # no GPS time
    plain.write(tmp_path / "plain.las")
    engine = hsurf.Engine(pca_model_bytes(16), threads=1, memory_budget_mb=16)
    trajectory = hsurf.Trajectory(*_drive(0.0, 1.0))
    with pytest.raises(InputError, match="point format 2 has no gps_time"):
        process_las(tmp_path / "plain.las", tmp_path / "o.las", engine, orient="viewpoint",
                    viewpoint=trajectory)
    with pytest.raises(InputError, match="a trajectory is only used by orient='viewpoint'"):
        process_las(tmp_path / "plain.las", tmp_path / "o.las", engine, orient="mst",
                    viewpoint=trajectory)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.las"]
