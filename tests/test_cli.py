"""The ``hsurf normals`` and ``hsurf demo`` commands: results, exit codes, messages, atomicity."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

import hsurf
from hsurf import cli

from conftest import noisy_sphere, shared_data
from reference import angle_deg

P = 16


@pytest.fixture
def model(tmp_path, pca_model_bytes):
    """A tiny contract model (PCA normal of 16-point patches) as a file."""
    path = tmp_path / "model.onnx"
    path.write_bytes(pca_model_bytes(P))
    return path


@pytest.fixture
def sphere(tmp_path):
    points, exact = noisy_sphere(2000, seed=3)
    path = tmp_path / "sphere.xyz"
    hsurf.write(path, points)
    return path, points, exact


def run(*argv) -> int:
    return cli.main([str(a) for a in argv])


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("hsurf: error: ")
    return err[0]


def test_normals_of_a_text_file(tmp_path, model, sphere, capsys):
    path, points, exact = sphere
    out = tmp_path / "out.ply"
    assert run("normals", path, "-o", out, "--model", model, "--threads", 1) == 0
    summary = capsys.readouterr().out
    assert "2,000 points" in summary and "points/s" in summary and str(out) in summary
    back, attributes = hsurf.read(out)
    np.testing.assert_array_equal(back, points)
    normals = attributes["normals"]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    cos = np.abs(np.sum(normals * exact, axis=1))
    angles = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    assert angles.max() < 10 and angles.mean() < 3


def test_quiet_prints_nothing_and_options_are_passed(tmp_path, model, sphere, capsys):
    path, _, _ = sphere
    out = tmp_path / "out.npy"
    assert run("normals", path, "-o", out, "--model", model, "--quiet", "--batch-size", 7,
               "--memory-budget", 64, "--fast", "--orient", "none") == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    assert np.load(out).shape == (2000, 6)


def test_fast_smoothing_is_passed_to_the_engine(tmp_path, sphere, capsys):
    from hsurf.testing import constant_normal_model

    path, points, _ = sphere
    model = tmp_path / "points.onnx"
    model.write_bytes(constant_normal_model(32, point_normals=8))
    for k in (0, 16):
        out = tmp_path / f"s{k}.npy"
        assert run("normals", path, "-o", out, "--model", model, "--quiet", "--fast",
                   "--fast-smoothing", k, "--orient", "none") == 0
        want = hsurf.Engine(model, mode="fast", fast_smoothing=k).estimate(np.load(out)[:, :3])
        np.testing.assert_allclose(np.load(out)[:, 3:], want, atol=1e-6)
    assert not np.allclose(np.load(tmp_path / "s0.npy"), np.load(tmp_path / "s16.npy"))
    with pytest.raises(SystemExit) as exit_info:  # argparse refuses it
        run("normals", path, "-o", tmp_path / "x.npy", "--model", model, "--fast-smoothing", -1)
    assert exit_info.value.code == 2
    assert "--fast-smoothing: expected a non-negative integer" in capsys.readouterr().err
    assert run("normals", path, "-o", tmp_path / "x.npy", "--model", model, "--fast",
               "--fast-smoothing", 5000) == 2
    assert "fast_smoothing must be an integer in [0, 1024]" in error_line(capsys)
    assert not (tmp_path / "x.npy").exists()


def test_fast_smoothing_min_is_passed_to_the_engine(tmp_path, sphere, capsys):
    from hsurf.testing import constant_normal_model

    path, points, _ = sphere
    model = tmp_path / "points.onnx"
    model.write_bytes(constant_normal_model(32, point_normals=8))
    out = tmp_path / "adaptive.npy"
    assert run("normals", path, "-o", out, "--model", model, "--quiet", "--fast",
               "--fast-smoothing", 48, "--fast-smoothing-min", 8, "--orient", "none") == 0
    want = hsurf.Engine(model, mode="fast", fast_smoothing=48,
                        fast_smoothing_min=8).estimate(np.load(out)[:, :3])
    np.testing.assert_allclose(np.load(out)[:, 3:], want, atol=1e-6)
    fixed = hsurf.Engine(model, mode="fast", fast_smoothing=48).estimate(np.load(out)[:, :3])
    assert angle_deg(fixed, want).max() > 0.01  # the option made a difference
    with pytest.raises(SystemExit) as exit_info:
        run("normals", path, "-o", tmp_path / "x.npy", "--model", model,
            "--fast-smoothing-min", -2)
    assert exit_info.value.code == 2
    assert "--fast-smoothing-min: expected a non-negative integer" in capsys.readouterr().err


def test_fast_coverage_is_passed_to_the_engine(tmp_path, sphere, capsys):
    from hsurf.testing import constant_normal_model

    path, _, _ = sphere
    model = tmp_path / "points.onnx"
    model.write_bytes(constant_normal_model(32, point_normals=8))
    results = {}
    for coverage in (1, 2):
        out = tmp_path / f"c{coverage}.npy"
        assert run("normals", path, "-o", out, "--model", model, "--quiet", "--fast",
                   "--fast-coverage", coverage, "--orient", "none") == 0
        results[coverage] = np.load(out)[:, 3:]
    for normals in results.values():
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert not np.array_equal(results[1], results[2])  # other seeds, other merges
    assert run("normals", path, "-o", tmp_path / "x.npy", "--model", model, "--fast",
               "--fast-coverage", 9) == 2
    assert "coverage = 9" in error_line(capsys)


def test_mode_options_choose_the_engine_mode(tmp_path, sphere, capsys):
    """Default --mode auto runs fast mode when the model has a point head; --fast and
    --per-point are shorthands of --mode; a model without the head runs per-point."""
    from hsurf.testing import constant_normal_model

    path, points, _ = sphere
    model = tmp_path / "points.onnx"
    model.write_bytes(constant_normal_model(32, point_normals=8))
    results = {}
    for name, options in {"default": [], "auto": ["--mode", "auto"], "fast": ["--fast"],
                          "mode fast": ["--mode", "fast"], "per-point": ["--per-point"],
                          "mode per-point": ["--mode", "per-point"]}.items():
        out = tmp_path / f"{name.replace(' ', '_')}.npy"
        assert run("normals", path, "-o", out, "--model", model, "--orient", "none",
                   *options) == 0
        expected = "per-point" if name.endswith("per-point") else "fast"
        assert f"mode {expected}," in capsys.readouterr().out
        results[name] = np.load(out)[:, 3:]
    engine = hsurf.Engine(model, mode="fast")
    np.testing.assert_allclose(results["default"], engine.estimate(points), atol=1e-6)
    for name in ("auto", "fast", "mode fast"):
        np.testing.assert_array_equal(results[name], results["default"])
    np.testing.assert_array_equal(results["mode per-point"], results["per-point"])
    engine.mode = "per-point"
    np.testing.assert_allclose(results["per-point"], engine.estimate(points), atol=1e-6)
    assert not np.allclose(results["per-point"], results["default"], atol=1e-3)
    with pytest.raises(SystemExit) as exit_info:
        run("normals", path, "-o", tmp_path / "x.npy", "--mode", "quick")
    assert exit_info.value.code == 2 and "'quick'" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_output_keeps_every_dimension(tmp_path, model, suffix):
    laspy = pytest.importorskip("laspy")
    source = shared_data("las", "simple1_4.las")
    out = tmp_path / f"out{suffix}"
    assert run("normals", source, "-o", out, "--model", model, "--quiet") == 0
    original, written = laspy.read(str(source)), laspy.read(str(out))
    assert written.header.point_format.id == original.header.point_format.id == 7
    for dim in original.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(written[dim]), np.asarray(original[dim]),
                                      err_msg=dim)
    normals = np.column_stack([written[d] for d in ("NormalX", "NormalY", "NormalZ")])
    assert normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_kitti_bin_is_oriented_towards_the_origin_by_default(tmp_path, model, capsys):
    gen = np.random.default_rng(0)
    ground = np.column_stack([gen.uniform(-20, 20, (3000, 2)), np.full(3000, -1.7)])
    scan = np.column_stack([ground, gen.random(3000)]).astype(np.float32)
    scan.tofile(tmp_path / "scan.bin")
    out = tmp_path / "scan.ply"
    assert run("normals", tmp_path / "scan.bin", "-o", out, "--model", model) == 0
    assert "orientation viewpoint" in capsys.readouterr().out
    points, attributes = hsurf.read(out)
    facing = np.sum(attributes["normals"] * (0 - points), axis=1)
    assert (facing > 0).all()  # ground normals point up, towards the sensor
    np.testing.assert_array_equal(attributes["intensity"], scan[:, 3])
    assert run("normals", tmp_path / "scan.bin", "-o", out, "--model", model,
               "--viewpoint", "0,0,-100", "--quiet") == 0
    assert (hsurf.read(out)[1]["normals"][:, 2] < 0).all()


def test_mst_orientation(tmp_path, model, sphere):
    pytest.importorskip("hsurf.orient")
    pytest.importorskip("scipy")
    path, points, _ = sphere
    out = tmp_path / "o.npy"
    assert run("normals", path, "-o", out, "--model", model, "--orient", "mst", "--quiet") == 0
    normals = np.load(out)[:, 3:]
    outward = np.sum(normals * points, axis=1) > 0
    assert max(outward.mean(), 1 - outward.mean()) > 0.99


def test_non_finite_points_get_nan_normals(tmp_path, model):
    points, _ = noisy_sphere(500, seed=1)
    points[[3, 77]] = np.nan  # e.g. invalid pixels of an organised PCD
    hsurf.write(tmp_path / "holes.pcd", points)
    out = tmp_path / "holes.ply"
    assert run("normals", tmp_path / "holes.pcd", "-o", out, "--model", model, "--quiet") == 0
    normals = hsurf.read(out)[1]["normals"]
    assert np.isnan(normals[[3, 77]]).all() and np.isfinite(np.delete(normals, [3, 77], 0)).all()


def test_an_empty_cloud_gives_an_empty_cloud_in_every_format(tmp_path, model, capsys):
    """As LAS to LAS does (an empty tile of a batch is not an error); a few points still are."""
    hsurf.write(tmp_path / "empty.ply", np.zeros((0, 3)))
    for suffix in (".ply", ".xyz", ".csv", ".pcd", ".npy", ".las"):
        out = tmp_path / f"out{suffix}"
        assert run("normals", tmp_path / "empty.ply", "-o", out, "--model", model) == 0
        assert "0 points" in capsys.readouterr().out
        assert hsurf.read(out)[0].shape == (0, 3)
    assert hsurf.read(tmp_path / "out.ply")[1]["normals"].shape == (0, 3)
    hsurf.write(tmp_path / "few.ply", np.random.default_rng(0).normal(size=(P - 1, 3)))
    assert run("normals", tmp_path / "few.ply", "-o", tmp_path / "few_out.ply",
               "--model", model) == 2
    assert "needs at least 16" in error_line(capsys)
    assert not (tmp_path / "few_out.ply").exists()


def test_las_to_las_faces_the_viewpoint_given(tmp_path, model, capsys):
    """--viewpoint reaches the out-of-core LAS path: a viewpoint above a UTM-sized scene, not
    the origin hundreds of kilometres away."""
    laspy = pytest.importorskip("laspy")
    src = shared_data("las", "simple.las")
    a = laspy.read(src)
    points = np.stack([a.x, a.y, a.z], axis=1)
    viewpoint = points.mean(axis=0) + [0.0, 0.0, 500.0]
    out = tmp_path / "o.las"
    assert run("normals", src, "-o", out, "--model", model, "--quiet",
               "--viewpoint", ",".join(str(v) for v in viewpoint)) == 0
    b = laspy.read(out)
    normals = np.stack([np.asarray(b[d]) for d in ("NormalX", "NormalY", "NormalZ")], axis=1)
    finite = np.isfinite(normals).all(axis=1)
    assert finite.mean() > 0.99
    facing = np.einsum("ij,ij->i", normals[finite].astype(np.float64),
                       viewpoint - points[finite])
    assert np.all(facing >= 0)


def test_memory_budget_gives_the_network_a_quarter(tmp_path, model, sphere, monkeypatch):
    """--memory-budget is the run's working memory; the Engine's batches get a quarter."""
    import hsurf.engine

    budgets = []
    init = hsurf.engine.Engine.__init__

    def spy(self, *args, **kwargs):
        budgets.append(kwargs.get("memory_budget_mb"))
        init(self, *args, **kwargs)

    monkeypatch.setattr(hsurf.engine.Engine, "__init__", spy)
    assert run("normals", sphere[0], "-o", tmp_path / "o.ply", "--model", model, "--quiet",
               "--memory-budget", "400") == 0
    assert budgets == [100.0]


# --- errors: one line on stderr, exit code 2 --------------------------------------------------

def test_missing_input(tmp_path, model, capsys):
    assert run("normals", tmp_path / "nope.ply", "-o", tmp_path / "o.ply", "--model", model) == 2
    assert "nope.ply: no such file" in error_line(capsys)


def test_unknown_extensions(tmp_path, model, sphere, capsys):
    (tmp_path / "mesh.obj").write_text("v 0 0 0\n")
    assert run("normals", tmp_path / "mesh.obj", "-o", tmp_path / "o.ply", "--model", model) == 2
    assert "unknown point-cloud extension '.obj'" in error_line(capsys)
    assert run("normals", sphere[0], "-o", tmp_path / "o.obj", "--model", model) == 2
    line = error_line(capsys)
    assert "unknown output extension '.obj'" in line
    assert ".ply" in line and ".bin" not in line  # only outputs that can hold normals
    assert run("normals", sphere[0], "-o", tmp_path / "o.bin", "--model", model) == 2
    assert "cannot store normals" in error_line(capsys)


def test_output_errors_found_before_any_work(tmp_path, model, sphere, monkeypatch, capsys):
    """A file where the output's folder should be, a folder of other formats than LAS/LAZ,
    and .laz when laspy has no LAZ backend (a broken install): one line, nothing written."""
    import laspy

    (tmp_path / "a_file").write_text("")
    assert run("normals", sphere[0], "-o", tmp_path / "a_file" / "o.ply", "--model", model) == 2
    assert "the output folder" in (line := error_line(capsys)) and "is a file, not a folder" in line
    scans = tmp_path / "scans"
    scans.mkdir()
    hsurf.write(scans / "one.ply", sphere[1])
    assert run("normals", scans, "-o", tmp_path / "out", "--model", model) == 2
    line = error_line(capsys)
    assert "no LAS/LAZ input found in" in line and "one file at a time" in line
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
    assert run("normals", sphere[0], "-o", tmp_path / "o.laz", "--model", model) == 2
    assert "writing LAZ needs a LAZ backend" in error_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "model.onnx", "scans",
                                                          "sphere.xyz"]


@pytest.mark.parametrize("name, data, message", [
    ("corrupt.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
                    b"property float x\nproperty float y\nproperty float z\nend_header\n"
                    + b"\0" * 100, "early end-of-file"),
    ("corrupt.las", b"LASF" + b"\0" * 100, "not a readable LAS/LAZ file"),
    ("corrupt.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 100\n"
                    b"POINTS 100\nDATA binary\n" + b"\0" * 12, "declares 100 points"),
    ("corrupt.xyz", b"1 2 3\nfour five six\n", "not a table of numbers"),
    ("empty.laz", b"", "the file is empty"),
    ("odd.bin", b"\0" * 10, "not a whole number"),
])
def test_unreadable_input(tmp_path, model, capsys, name, data, message):
    (tmp_path / name).write_bytes(data)
    assert run("normals", tmp_path / name, "-o", tmp_path / "o.ply", "--model", model) == 2
    line = error_line(capsys)
    assert name in line and message in line
    assert not (tmp_path / "o.ply").exists()


def test_damaged_laz_to_las_is_a_file_error(tmp_path, model, capsys):
    """The LAS-to-LAS path reads through its own chunked reader: same errors as the others."""
    gen = np.random.default_rng(3)
    hsurf.write(tmp_path / "good.laz", gen.normal(size=(20_000, 3)))
    raw = (tmp_path / "good.laz").read_bytes()
    (tmp_path / "cut.laz").write_bytes(raw[: len(raw) * 2 // 3])
    assert run("normals", tmp_path / "cut.laz", "-o", tmp_path / "o.las", "--model", model) == 2
    assert "cut.laz: not a readable LAS/LAZ file" in error_line(capsys)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith((".o.las", "o.las"))]


def test_las_output_of_non_finite_points_is_refused_before_the_work(tmp_path, model, sphere,
                                                                     capsys, monkeypatch):
    points = sphere[1].copy()
    points[:7] = np.nan
    hsurf.write(tmp_path / "holes.xyz", points)

    def no_work(*args, **kwargs):
        raise AssertionError("estimated before refusing the output")

    monkeypatch.setattr(hsurf.Engine, "estimate", no_work)
    assert run("normals", tmp_path / "holes.xyz", "-o", tmp_path / "o.las", "--model",
               model) == 2
    assert "7 points have NaN or infinite coordinates, which .las cannot store" in \
        error_line(capsys)
    assert not (tmp_path / "o.las").exists()


def test_output_folder_does_not_exist(tmp_path, model, sphere, capsys):
    out = tmp_path / "missing" / "o.ply"
    assert run("normals", sphere[0], "-o", out, "--model", model) == 2
    assert "the output folder" in error_line(capsys) and not out.parent.exists()


def test_bad_options(tmp_path, model, sphere, capsys):
    assert run("normals", sphere[0], "-o", tmp_path / "o.ply", "--model", model,
               "--orient", "viewpoint") == 2
    assert "needs --viewpoint" in error_line(capsys)
    assert run("normals", sphere[0], "-o", tmp_path / "o.ply", "--model", model,
               "--orient", "mst", "--viewpoint", "0,0,0") == 2
    assert "only used by --orient viewpoint" in error_line(capsys)
    assert run("normals", sphere[0], "-o", tmp_path / "o.ply",
               "--model", tmp_path / "none.onnx") == 2
    assert "model file not found" in error_line(capsys)
    tiny = tmp_path / "tiny.xyz"
    tiny.write_text("0 0 0\n1 0 0\n0 1 0\n")
    assert run("normals", tiny, "-o", tmp_path / "o.ply", "--model", model) == 2
    assert "needs at least 16" in error_line(capsys)
    with pytest.raises(SystemExit) as exit_info:  # argparse: usage + exit 2
        run("normals", sphere[0], "-o", tmp_path / "o.ply", "--viewpoint", "1,2")
    assert exit_info.value.code == 2
    assert "expected X,Y,Z" in capsys.readouterr().err


def test_paths_the_system_refuses_and_empty_paths(tmp_path, model, sphere, capsys):
    """A name longer than the file system allows is a one-line error (exit 2), not an
    OSError traceback; an empty path (an unset shell variable) is refused, where it would
    have meant a tiles run over the working folder."""
    long_name = "a" * 300 + ".ply"
    assert run("normals", sphere[0], "-o", tmp_path / long_name, "--model", model) == 2
    assert "File name too long" in error_line(capsys)
    assert run("normals", tmp_path / long_name, "-o", tmp_path / "o.ply", "--model",
               model) == 2
    assert "File name too long" in error_line(capsys)
    for argv in (["normals", "", "-o", tmp_path / "o.ply"],
                 ["normals", sphere[0], "-o", ""],
                 ["normals", sphere[0], "-o", tmp_path / "o.ply", "--viewpoint", "1_0,2,3"]):
        with pytest.raises(SystemExit) as stop:
            run(*argv, "--model", model)
        assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "an empty path" in err and "expected X,Y,Z" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "sphere.xyz"]


def test_output_through_a_link_replaces_the_file_it_names(tmp_path, model, sphere):
    """-o naming a symbolic link (also in place, the input through the same link): the
    linked file gets the normals and the link stays a link."""
    data = tmp_path / "data"
    data.mkdir()
    hsurf.write(data / "scan.ply", sphere[1])
    (tmp_path / "scan.ply").symlink_to(data / "scan.ply")
    assert run("normals", tmp_path / "scan.ply", "-o", tmp_path / "scan.ply", "--model",
               model, "--quiet") == 0
    assert (tmp_path / "scan.ply").is_symlink()
    _, attributes = hsurf.read(data / "scan.ply")
    assert attributes["normals"].shape == (2000, 3)
    las = shared_data("las", "simple.las")
    (data / "s.las").write_bytes(las.read_bytes())
    (tmp_path / "s.las").symlink_to(data / "s.las")
    assert run("normals", tmp_path / "s.las", "-o", tmp_path / "s.las", "--model", model,
               "--quiet") == 0
    assert (tmp_path / "s.las").is_symlink()
    assert "normals" in hsurf.read(data / "s.las")[1]
    assert sorted(p.name for p in data.iterdir()) == ["s.las", "scan.ply"]


@pytest.mark.parametrize("suffix", [".ply", ".las"])
def test_an_output_that_is_a_pipe_or_device_is_refused_before_any_work(tmp_path, model,
                                                                      sphere, capsys, suffix):
    """The rename ending an atomic write replaced a pipe or device (a link to /dev/null run
    as root replaced /dev/null) with a regular file; such a target is now refused."""
    source = sphere[0]
    if suffix == ".las":  # the out-of-core LAS path
        source = tmp_path / "in.las"
        source.write_bytes(shared_data("las", "simple.las").read_bytes())
    pipe = tmp_path / f"pipe{suffix}"
    os.mkfifo(pipe)
    link = tmp_path / f"link{suffix}"
    link.symlink_to(pipe)
    for target in (pipe, link):
        assert run("normals", source, "-o", target, "--model", model, "--quiet") == 2
        assert f"{pipe}: is not a regular file (a device, pipe or socket)" in error_line(capsys)
        assert stat.S_ISFIFO(os.stat(pipe).st_mode) and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        {"model.onnx", "sphere.xyz", source.name, pipe.name, link.name})


def test_full_disk_in_las_to_las_is_a_one_line_error(tmp_path, model):
    """The out-of-core run's own temporary files on a full disk (a file size limit stands in
    for it): one line naming the output, nothing left behind."""
    import resource
    import signal

    src = tmp_path / "in.las"
    src.write_bytes(shared_data("las", "simple.las").read_bytes())
    out = tmp_path / "out"
    out.mkdir()

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, resource.RLIM_INFINITY))

    done = subprocess.run(
        [sys.executable, "-m", "hsurf", "normals", str(src), "-o", str(out / "o.las"),
         "--model", str(model), "--quiet"],
        capture_output=True, text=True, preexec_fn=limit, timeout=300)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith("hsurf: error: ") and "o.las: the run's temporary files" in \
        lines[0], lines[0]
    assert not list(out.iterdir())


def test_a_huge_memory_budget_is_not_allocated_up_front(tmp_path, model, capsys):
    src = shared_data("las", "simple.las")
    for budget in ("1000000", "1e20"):
        assert run("normals", src, "-o", tmp_path / "o.las", "--model", model, "--quiet",
                   "--memory-budget", budget) == 0


def test_exit_codes_from_a_real_process(tmp_path, model):
    result = subprocess.run(
        [sys.executable, "-m", "hsurf", "normals", str(tmp_path / "gone.las"), "-o",
         str(tmp_path / "o.las"), "--model", str(model)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip() == f"hsurf: error: {tmp_path / 'gone.las'}: no such file"


# --- Ctrl-C and failures: exit 130, no partial output ------------------------------------------

def test_ctrl_c_during_estimation(tmp_path, model, sphere, monkeypatch, capsys):
    def interrupted(self, points, indices=None, progress=None):
        progress(10, len(points))
        raise KeyboardInterrupt

    monkeypatch.setattr(hsurf.Engine, "estimate", interrupted)
    out = tmp_path / "o.ply"
    assert run("normals", sphere[0], "-o", out, "--model", model) == 130
    assert "interrupted" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "sphere.xyz"]


@pytest.mark.parametrize("error, code", [(KeyboardInterrupt, 130), (OSError, 2)])
def test_interrupted_or_failing_write_leaves_nothing(tmp_path, model, sphere, monkeypatch,
                                                     error, code):
    from hsurf.io import formats, ply

    def broken(path, points, normals, attributes, **options):
        ply.write_ply(path, points, normals, attributes, **options)  # a whole file, then...
        raise error("stopped")

    monkeypatch.setitem(formats._BY_SUFFIX, ".ply",
                        formats.Format("PLY", (".ply",), ply.read_ply, broken))
    out = tmp_path / "o.ply"
    assert run("normals", sphere[0], "-o", out, "--model", model, "--quiet") == code
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "sphere.xyz"]


@pytest.mark.parametrize("parent_blocks, terminate", [(False, False), (True, False),
                                                      (False, True)],
                         ids=["plain", "parent-blocks-sigint", "sigterm"])
def test_real_sigint_exits_130_without_output(tmp_path, parent_blocks, terminate):
    """A real Ctrl-C (SIGINT) to a running ``hsurf normals`` on a scan of a few 100k points;
    also when the parent had SIGINT blocked (a child inherits the signal mask), and SIGTERM
    (a batch system's stop: exit 143, cleaned up the same way)."""
    import signal
    import time

    source = shared_data("las", "lone-star.laz")
    out = tmp_path / "o.las"
    blocked_here = signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    if parent_blocks:
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
    try:
        # SIGINT's default disposition in the child, as a terminal gives it: when this test
        # runs in a background job (`nohup ... &`), SIGINT is ignored and children inherit that.
        process = subprocess.Popen(
            [sys.executable, "-X", "faulthandler", "-m", "hsurf", "normals", str(source),
             "-o", str(out), "--threads", "1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    finally:
        if parent_blocks and not blocked_here:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    # The run has started once process_las made its temporary folder beside the output.
    deadline = time.monotonic() + 60
    while not any(tmp_path.iterdir()) and process.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    sent = signal.SIGTERM if terminate else signal.SIGINT
    process.send_signal(sent)
    try:
        _, err = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)  # faulthandler prints every thread's stack
        _, err = process.communicate(timeout=30)
        pytest.fail(f"no exit 60 s after SIGINT (SIGINT blocked in the test process: "
                    f"{blocked_here}); the child's stacks:\n{err[-6000:]}")
    if process.returncode == 0:
        pytest.skip("the run finished before the signal arrived (a fast machine)")
    assert process.returncode != -sent, "the signal was not handled"
    assert process.returncode == (143 if terminate else 130), err
    assert ("terminated" if terminate else "interrupted") in err
    assert list(tmp_path.iterdir()) == []


def test_progress_bar_reports_points_rate_and_eta(capsys):
    pytest.importorskip("tqdm")
    from hsurf.commands.normals import _Progress

    with _Progress(1000, enabled=True) as progress:
        progress(250, 1000)
        progress(1000, 1000)
    err = capsys.readouterr().err
    assert "1.00k/1.00k" in err and "pt/s" in err and "<" in err  # done/total, rate, ETA
    with _Progress(10, enabled=False) as progress:
        progress(5, 10)
    assert capsys.readouterr().err == ""


# --- demo ------------------------------------------------------------------------------

def test_demo_writes_ply_and_png(tmp_path, capsys):
    pytest.importorskip("PIL")
    from PIL import Image

    out = tmp_path / "demo.ply"
    assert run("demo", "-o", out, "--threads", 2) == 0
    text = capsys.readouterr().out
    assert "RMSE deg" in text and "PCA k=32" in text and "demo.png" in text
    points, attributes = hsurf.read(out)
    assert len(points) > 50_000 and attributes["normals"].shape == points.shape
    sensor = np.array([0.0, 0.0, 1.8])
    facing = np.sum(attributes["normals"] * (sensor - points), axis=1)
    assert (facing[np.isfinite(facing)] >= 0).all()
    with Image.open(tmp_path / "demo.png") as picture:
        assert picture.format == "PNG" and picture.size == (960, 600)
        colours = np.asarray(picture.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(colours // 32, axis=0)) > 8  # many normal directions drawn


def test_demo_output_folder_missing(tmp_path, capsys):
    assert run("demo", "-o", tmp_path / "no" / "demo.ply") == 2
    assert "does not exist" in error_line(capsys)


def test_info_prints_the_runtime_the_metadata_and_the_default_mode(tmp_path, model, capsys):
    from hsurf.testing import constant_normal_model

    assert run("info", "--model", model) == 0
    out = capsys.readouterr().out
    assert out.startswith("ONNX Runtime ") and f"model: {model}" in out
    assert "hsurf.patch_size = 16" in out and "default mode: per-point" in out
    head = tmp_path / "head.onnx"
    head.write_bytes(constant_normal_model(32, point_normals=8))
    assert run("info", "--model", head) == 0
    out = capsys.readouterr().out
    assert "default mode: fast" in out
    assert "fast_smoothing 128, fast_smoothing_min 16)" in out


def test_info_on_the_default_model_cuts_long_values(capsys):
    """The shipped model's training record (thousands of characters) is cut at 200."""
    from hsurf.engine import Engine

    metadata = Engine(threads=1).metadata
    assert run("info") == 0
    lines = {line.split(" = ")[0].strip(): line for line in capsys.readouterr().out.splitlines()
             if " = " in line}
    for key, value in metadata.items():
        if len(value) < 200:
            assert lines[key] == f"  {key} = {value}"
        else:
            assert lines[key] == f"  {key} = {value[:200]}..."
    assert len(metadata["hsurf.training"]) > 1000 and len(metadata["hsurf.patch_size"]) < 10


def test_a_reader_that_closes_the_pipe_ends_the_run_quietly():
    """`hsurf info | head -1`: the reader is gone before the output is written. It printed
    'hsurf: error: Broken pipe' and exited 2."""
    process = subprocess.Popen([sys.executable, "-m", "hsurf", "info"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    process.stdout.close()
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 141 and err == "", err


def test_a_broken_pipe_that_is_not_stdout_is_an_error(monkeypatch, capsys):
    """Another pipe or socket that breaks (a Dask scheduler's connection, say) is reported,
    not taken for a reader of the output that went away (exit 141 without a word)."""
    from hsurf.commands import info

    def broken(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(info, "run", broken)
    assert run("info") == 2
    assert capsys.readouterr().err == "hsurf: error: Broken pipe\n"


def test_the_listed_normal_outputs_are_those_that_work(tmp_path, model, sphere, capsys):
    """The help and the errors list every format that stores normals (.csv and .pts were
    missing), from the format registry."""
    from hsurf.io.formats import normal_outputs

    listed = normal_outputs().replace(" or ", ", ").split(", ")
    assert {".csv", ".pts", ".e57", ".las", ".laz"} <= set(listed)
    for suffix in listed:
        if suffix in (".e57", ".laz"):
            continue  # optional backends; covered in tests/test_e57.py and tests/test_io.py
        assert run("normals", sphere[0], "-o", tmp_path / f"out{suffix}", "--model", model,
                   "--quiet") == 0, suffix
        assert hsurf.read(tmp_path / f"out{suffix}")[1]["normals"].shape == (2000, 3)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        run("normals", "--help")
    assert normal_outputs() in " ".join(capsys.readouterr().out.split())


def test_a_missing_optional_package_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    """hsurf train / export without torch (a plain `pip install .`) name the extra to install."""
    import importlib.util

    from hsurf.errors import MissingDependencyError

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "torch" else find_spec(name, *a))
    assert run("train", "--run-dir", tmp_path / "run") == 2
    assert "hsurf train needs torch: pip install 'hsurf[train]'" in error_line(capsys)
    assert run("export", tmp_path / "w.pt", "-o", tmp_path / "m.onnx") == 2
    assert "hsurf export needs torch" in error_line(capsys)
    assert not list(tmp_path.iterdir())
    assert issubclass(MissingDependencyError, ImportError)
