"""Tests of hsurf.evaluation and ``hsurf eval`` on generated PCPNet-format folders."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from hsurf import Engine, InputError, cli
from hsurf.evaluation import (
    Evaluation,
    evaluate,
    evaluate_shape,
    format_report,
    plot_error_heatmap,
    plot_pgp_curves,
    resolve_list,
    write_json,
)
from hsurf.metrics import pgp, pgp_auc, pgp_curve, rmse
from hsurf.training.data.pcpnet import read_shape, write_shape

from conftest import shared_data

TILT_DEG = 12.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------
# Fixture: a tiny PCPNet-format folder with exact normals


def _sphere(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v, v.copy()


def _box(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on the surface of the cube [-1, 1]^3 with their face normals."""
    gen = np.random.default_rng(seed)
    points = gen.uniform(-1.0, 1.0, size=(n, 3))
    axis = gen.integers(0, 3, size=n)
    side = gen.choice([-1.0, 1.0], size=n)
    rows = np.arange(n)
    points[rows, axis] = side
    normals = np.zeros((n, 3))
    normals[rows, axis] = side
    return points, normals


def _plane(seed: int) -> np.ndarray:
    """A jittered 40 x 40 grid in z = 0 (PCA gives exactly (0, 0, +-1) on it)."""
    gen = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(40.0), np.arange(40.0))
    xy = np.stack([x.ravel(), y.ravel()], axis=1) / 40 + gen.uniform(-0.005, 0.005, (1600, 2))
    return np.column_stack([xy, np.zeros(1600)])


def make_pcpnet_folder(root: Path) -> Path:
    """Writes shapes with exact normals and two list files; returns the folder.

    - ``sphere`` (with a .pidx of 300 queries) and ``box`` (no .pidx), list ``clean``, which
      also names an absent shape ``ghost``;
    - ``plane_exact`` (exact normals, .pidx of 200) and ``plane_tilted`` (even rows' truth
      tilted by 12 degrees, no .pidx), list ``planes``;
    - ``tiny`` (40 points), list ``small``.
    """
    folder = root / "pcpnet"
    points, normals = _sphere(3000, seed=1)
    write_shape(folder, "sphere", points, normals, np.arange(0, 3000, 10))
    points, normals = _box(3000, seed=2)
    write_shape(folder, "box", points, normals)
    plane = _plane(seed=3)
    up = np.tile([0.0, 0.0, 1.0], (1600, 1))
    write_shape(folder, "plane_exact", plane, up, np.arange(0, 1600, 8))
    tilted = up.copy()
    t = math.radians(TILT_DEG)
    tilted[0::2] = [0.0, math.sin(t), math.cos(t)]
    write_shape(folder, "plane_tilted", plane, tilted)
    points, normals = _sphere(40, seed=4)
    write_shape(folder, "tiny", points, normals)
    (folder / "clean.txt").write_text("sphere\nbox\n\nghost\n")
    (folder / "planes.txt").write_text("plane_exact\nplane_tilted\n")
    (folder / "small.txt").write_text("tiny\nsphere\n")
    return folder


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return make_pcpnet_folder(tmp_path_factory.mktemp("evaluation"))


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    pytest.importorskip("onnx")
    from hsurf.testing import constant_normal_model

    path = tmp_path_factory.mktemp("model") / "pca32.onnx"
    path.write_bytes(constant_normal_model(32))
    return path


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG file, checking its signature and IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


# ---------------------------------------------------------------------------
# Metrics, checked by hand


def test_metrics_by_hand():
    angles = np.array([0.0, 3.0, 4.0, 12.0, np.nan])  # NaN counts as 90 degrees
    assert rmse(angles) == pytest.approx(math.sqrt((0 + 9 + 16 + 144 + 8100) / 5))
    assert pgp(angles) == {5: 60.0, 10: 60.0, 15: 80.0, 20: 80.0, 25: 80.0, 30: 80.0}
    curve = pgp_curve(angles, np.array([0.0, 3.0, 3.5, 90.0, 91.0]))
    np.testing.assert_allclose(curve, [0.0, 20.0, 40.0, 80.0, 100.0])  # strictly below
    assert np.isnan(pgp_curve(np.array([]), np.array([1.0]))).all()
    # Every point exact: 100 % from the first step on, area 1 minus the first half-step.
    t = np.linspace(0, 90, 181)
    assert pgp_auc(t, pgp_curve(np.zeros(10), t)) == pytest.approx(1 - 0.25 / 90)
    for bad_t, bad_c in [([], []), ([5.0], [1.0]), ([5.0, 5.0], [1.0, 2.0]), ([0, 1], [1.0])]:
        with pytest.raises(ValueError, match="positive range"):
            pgp_auc(np.array(bad_t), np.array(bad_c))
    # PGP counts errors strictly below each threshold: a tie is not good.
    assert pgp(np.array([5.0, 10.0]))[5] == 0.0 and pgp(np.array([5.0, 10.0]))[10] == 50.0


def test_angle_errors_do_not_need_unit_vectors():
    """Estimates and ground truth of any length: only directions count (unoriented)."""
    from hsurf.metrics import angle_errors

    np.testing.assert_allclose(angle_errors(np.array([[0.0, 0, 2]]), np.array([[0.0, 0, 5]])),
                               [0.0], atol=1e-6)
    np.testing.assert_allclose(angle_errors(np.array([[1.0, 0, 0]]), np.array([[3.0, 3, 0]])),
                               [45.0], atol=1e-6)
    np.testing.assert_allclose(angle_errors(np.array([[0.0, 0, -3]]), np.array([[0.0, 0.5, 0.5]])),
                               [45.0], atol=1e-6)


def test_plane_lists_by_hand(folder):
    result = evaluate(folder, [folder / "planes.txt"], pca_k=(32, 128), threads=1)
    assert result.methods == ["PCA k=32", "PCA k=128"]
    exact, tilted = result.shapes["plane_exact"], result.shapes["plane_tilted"]
    assert exact.query_source == "pidx" and exact.query_indices.size == 200
    assert tilted.query_source == "all points" and tilted.query_indices.size == 1600
    for method in result.methods:
        assert exact.rmse(method) < 1e-3
        # Half the points 12 degrees off, half exact: RMSE = sqrt(12^2 / 2).
        assert tilted.rmse(method) == pytest.approx(TILT_DEG / math.sqrt(2), abs=1e-3)
        row = result.rmse_table()[method]
        assert row["planes"] == pytest.approx(TILT_DEG / math.sqrt(2) / 2, abs=1e-3)
        assert row["average"] == row["planes"]
        pgp_row = result.pgp_table()[method]["planes"]
        assert pgp_row == {5: 75.0, 10: 75.0, 15: 100.0, 20: 100.0, 25: 100.0, 30: 100.0}
    report = format_report(result)
    assert "no .pidx file, all points used as queries: plane_tilted" in report


# ---------------------------------------------------------------------------
# The model against PCA


def test_constant_model_equals_pca_at_its_patch_size(folder, model_file):
    engine = Engine(model_file, threads=1)
    result = evaluate(folder, ["clean", "planes"], engine=engine, pca_k=(32, 64), threads=1)
    model = result.methods[0]
    assert model == "hsurf (constant-normal)" and result.model["patch_size"] == 32
    for shape in result.shapes.values():
        np.testing.assert_allclose(shape.errors[model], shape.errors["PCA k=32"], atol=1e-3)
    table = result.rmse_table()
    for column in ("clean", "planes", "average"):
        assert table[model][column] == pytest.approx(table["PCA k=32"][column], abs=1e-4)
    assert result.auc()[model] == pytest.approx(result.auc()["PCA k=32"], abs=1e-6)
    # A clean sphere has no edges: PCA is nearly exact everywhere.
    assert result.shapes["sphere"].rmse("PCA k=32") < 2.0
    # The box has edges: larger errors, yet most points good.
    assert result.pgp_table()["PCA k=32"]["clean"][10] > 80.0


def test_missing_and_small_shapes_are_reported(folder):
    result = evaluate(folder, ["clean", "small"], pca_k=(32, 64), threads=1)
    clean, small = result.lists
    assert clean.name == "clean" and clean.shapes == ["sphere", "box"]
    assert clean.missing == ["ghost"]
    assert small.shapes == ["sphere"] and "tiny" in small.skipped
    assert "40 points" in small.skipped["tiny"]
    assert set(result.shapes) == {"sphere", "box"}  # sphere evaluated once for both lists
    report = format_report(result)
    assert "clean: 1 listed shape(s) missing from the folder, skipped: ghost" in report
    assert "small: tiny skipped" in report
    assert "no .pidx file, all points used as queries: box" in report


def test_list_with_no_shape_is_left_out_of_the_average(folder, tmp_path):
    empty = tmp_path / "absent_only.txt"
    empty.write_text("ghost\nphantom\n")
    result = evaluate(folder, [empty, "planes"], pca_k=(32,), threads=1)
    row = result.rmse_table()["PCA k=32"]
    assert math.isnan(row["absent_only"]) and row["average"] == row["planes"]
    assert "absent_only: no shape evaluated" in format_report(result)
    json_path = tmp_path / "out.json"
    write_json(result, json_path)
    data = json.loads(json_path.read_text())
    assert data["rmse"]["PCA k=32"]["absent_only"] is None
    assert data["lists"][0]["missing"] == ["ghost", "phantom"]


def test_max_queries_is_a_seeded_subsample(folder):
    shape = read_shape(folder, "sphere")
    a = evaluate_shape(shape, pca_k=(32,), max_queries=50, seed=7, threads=1)
    b = evaluate_shape(shape, pca_k=(32,), max_queries=50, seed=7, threads=1)
    c = evaluate_shape(shape, pca_k=(32,), max_queries=50, seed=8, threads=1)
    assert a.query_indices.size == 50
    np.testing.assert_array_equal(a.query_indices, b.query_indices)
    assert not np.array_equal(a.query_indices, c.query_indices)
    assert np.isin(a.query_indices, shape.query_indices).all()  # drawn from the .pidx
    for bad in (0, 10.0, True, "50"):
        with pytest.raises(InputError, match="max_queries must be a positive integer"):
            evaluate_shape(shape, pca_k=(32,), max_queries=bad, threads=1)


def test_resolve_list(folder, tmp_path):
    assert resolve_list(folder, "planes") == folder / "planes.txt"
    (folder.parent / "elsewhere.txt").write_text("sphere\n")
    assert resolve_list(folder, folder.parent / "elsewhere.txt").name == "elsewhere.txt"
    with pytest.raises(FileNotFoundError, match="list file not found"):
        resolve_list(folder, tmp_path / "nope.txt")


# ---------------------------------------------------------------------------
# Plots and JSON


def test_plots_are_valid_pngs(folder, tmp_path):
    pytest.importorskip("matplotlib")
    result = evaluate(folder, ["clean", "planes"], pca_k=(32, 64), threads=1)
    curve = tmp_path / "auc.png"
    plot_pgp_curves(result, curve)
    width, height = png_size(curve)
    assert width >= 300 and height >= 200 and curve.stat().st_size > 5_000
    sphere = result.shapes["sphere"]
    heat = tmp_path / "heat.png"
    points = read_shape(folder, "sphere").points[sphere.query_indices]
    plot_error_heatmap(points, sphere.errors, heat, title="sphere")
    width, height = png_size(heat)
    assert width >= 300 and height >= 200 and heat.stat().st_size > 5_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["auc.png", "heat.png"]  # no temp


def test_json_round_trip(folder, tmp_path):
    result: Evaluation = evaluate(folder, ["clean"], pca_k=(32,), max_queries=100, threads=1)
    path = tmp_path / "r.json"
    write_json(result, path)
    data = json.loads(path.read_text())
    assert data["methods"] == ["PCA k=32"] and data["max_queries"] == 100
    assert data["rmse"]["PCA k=32"]["clean"] == pytest.approx(
        result.rmse_table()["PCA k=32"]["clean"])
    assert set(data["pgp"]["PCA k=32"]["average"]) == {"5", "10", "15", "20", "25", "30"}
    assert len(data["curve"]["thresholds_deg"]) == len(data["curve"]["pgp_percent"]["PCA k=32"])
    shapes = {s["name"]: s for s in data["shapes"]}
    assert shapes["box"]["query_source"] == "all points" and shapes["box"]["queries"] == 100


# ---------------------------------------------------------------------------
# The command line


def test_cli_end_to_end(folder, model_file, tmp_path, capsys, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    code = cli.main([
        "eval", str(folder), "--lists", "clean", str(folder / "planes.txt"),
        "--model", str(model_file), "--threads", "1", "--pca-k", "32", "64",
        "--json", "out.json", "--plot", "auc.png", "--heatmap", "box", "--max-queries", "500",
        "--quiet",
    ])
    out = capsys.readouterr().out
    assert code == 0
    assert "RMSE (unoriented angle" in out and "PGP (%" in out
    header = next(line for line in out.splitlines() if line.startswith("method"))
    assert header.split() == ["method", "clean", "planes", "average"]
    model_row = next(line for line in out.splitlines() if line.startswith("hsurf (constant"))
    pca_row = next(line for line in out.splitlines() if line.startswith("PCA k=32 "))
    assert model_row.split()[-3:] == pca_row.split()[-3:]  # same numbers as PCA at k = P
    assert "skipped: ghost" in out
    data = json.loads((tmp_path / "out.json").read_text())
    assert data["methods"] == ["hsurf (constant-normal)", "PCA k=32", "PCA k=64"]
    png_size(tmp_path / "auc.png")
    png_size(tmp_path / "box-errors.png")  # the default heat-map name


def test_cli_mode_is_used_and_reported(folder, tmp_path, capsys):
    from hsurf.testing import constant_normal_model

    model = tmp_path / "head.onnx"
    model.write_bytes(constant_normal_model(32, point_normals=8))
    reports = {}
    for mode in ("auto", "per-point", "fast"):
        out = tmp_path / f"{mode}.json"
        assert cli.main(["eval", str(folder), "--lists", "planes", "--model", str(model),
                         "--threads", "1", "--pca-k", "32", "--mode", mode, "--json",
                         str(out), "--quiet"]) == 0
        expected = "per-point" if mode == "per-point" else "fast"
        assert f"mode {expected}" in capsys.readouterr().out
        reports[mode] = json.loads(out.read_text())
        assert reports[mode]["model"]["mode"] == expected
    assert reports["auto"]["lists"] == reports["fast"]["lists"]
    # --mode fast with a model without the head: per-point, with the note hsurf normals gives.
    out = tmp_path / "fallback.json"
    code = cli.main(["eval", str(folder), "--lists", "planes", "--model", str(model_file_of(
        tmp_path)), "--threads", "1", "--pca-k", "32", "--mode", "fast", "--json", str(out)])
    captured = capsys.readouterr()
    assert code == 0 and "mode per-point" in captured.out
    assert "hsurf: note: this model has no patch-to-patch head; --fast runs per-point mode" \
        in captured.err
    assert json.loads(out.read_text())["model"]["mode"] == "per-point"


def model_file_of(root: Path) -> Path:
    """A contract model without a point head."""
    from hsurf.testing import constant_normal_model

    path = root / "no-head.onnx"
    path.write_bytes(constant_normal_model(32))
    return path


def test_cli_heatmap_of_a_shape_outside_the_lists(folder, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    code = cli.main([
        "eval", str(folder), "--lists", "planes", "--threads", "1", "--pca-k", "32",
        "--heatmap", "sphere", "--heatmap-png", str(tmp_path / "s.png"), "--quiet",
    ])
    assert code == 0
    png_size(tmp_path / "s.png")


@pytest.mark.parametrize("extra, message", [
    (["--lists", "nope"], "list file not found"),
    (["--lists", "planes", "--heatmap", "ghost"], "not in"),
    (["--lists", "planes", "--heatmap-png", "h.png"], "--heatmap-png needs --heatmap"),
    (["--lists", "planes", "--heatmap", "tiny"], "--heatmap: tiny has 40 points; evaluating "
                                                 "needs 512"),
])
def test_cli_errors(folder, capsys, extra, message, monkeypatch):
    import hsurf.evaluation

    def no_work(*args, **kwargs):
        raise AssertionError("evaluated before the error")

    if "--heatmap" in extra:  # found before the evaluation
        monkeypatch.setattr(hsurf.evaluation, "evaluate", no_work)
    assert cli.main(["eval", str(folder), "--threads", "1", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hsurf: error: ") and message in err, err


def test_cli_seed_must_not_be_negative(folder, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["eval", str(folder), "--lists", "planes", "--seed", "-1", "--max-queries", "2"])
    assert stop.value.code == 2
    assert "--seed: expected a non-negative integer, got '-1'" in capsys.readouterr().err
    with pytest.raises(InputError, match="seed must be a non-negative integer, not -1"):
        evaluate(folder, ["planes"], pca_k=(32,), max_queries=2, seed=-1)


def test_cli_output_destinations_are_checked_before_the_evaluation(folder, tmp_path, capsys,
                                                                 monkeypatch):
    import hsurf.evaluation

    def no_work(*args, **kwargs):
        raise AssertionError("evaluated before checking the outputs")

    monkeypatch.setattr(hsurf.evaluation, "evaluate", no_work)
    for option, value in [("--json", tmp_path / "no" / "r.json"), ("--plot", tmp_path),
                          ("--heatmap-png", tmp_path / "no" / "h.png")]:
        extra = ["--heatmap", "sphere"] if option == "--heatmap-png" else []
        code = cli.main(["eval", str(folder), "--lists", "planes", "--threads", "1", option,
                         str(value), *extra])
        assert code == 2, option
        assert option in capsys.readouterr().err


def test_list_files_comments_bom_and_bad_bytes(folder, tmp_path):
    from hsurf.training.data.pcpnet import PcpnetFormatError, read_list

    listing = tmp_path / "commented.txt"
    listing.write_bytes(b"\xef\xbb\xbfsphere\r\n# the planes come next\n\nplane_exact\n")
    assert read_list(listing) == ["sphere", "plane_exact"]
    (tmp_path / "latin1.txt").write_bytes(b"sphere\nplan\xe9\n")
    with pytest.raises(PcpnetFormatError, match="latin1.txt:2: not UTF-8 text"):
        read_list(tmp_path / "latin1.txt")


def test_data_files_skip_a_bom_and_name_an_index_beyond_64_bits(tmp_path):
    from hsurf.training.data.pcpnet import PcpnetFormatError, read_index_file, read_vector_file

    (tmp_path / "bom.xyz").write_bytes(b"\xef\xbb\xbf1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(read_vector_file(tmp_path / "bom.xyz"), [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "bom.pidx").write_bytes(b"\xef\xbb\xbf1\n2\n")
    np.testing.assert_array_equal(read_index_file(tmp_path / "bom.pidx", 10), [1, 2])
    (tmp_path / "big.pidx").write_text("1\n2\n99999999999999999999999\n")
    with pytest.raises(PcpnetFormatError, match="big.pidx:3: index 99999999999999999999999 is "
                                                "beyond 64 bits"):
        read_index_file(tmp_path / "big.pidx", 10)


def test_shape_without_usable_queries_is_skipped_with_a_reason(tmp_path):
    points, normals = _sphere(2000, seed=5)
    root = tmp_path / "pcpnet"
    write_shape(root, "good", points, normals, np.arange(0, 2000, 20))
    write_shape(root, "blank", points, normals)
    (root / "blank.pidx").write_text("")
    (root / "list.txt").write_text("good\nblank\n")
    result = evaluate(root, ["list"], pca_k=(32,), threads=1)
    entry = result.lists[0]
    assert entry.shapes == ["good"] and list(entry.skipped) == ["blank"]
    assert "no query point with a ground-truth normal" in entry.skipped["blank"]
    assert math.isfinite(result.rmse_table()["PCA k=32"]["list"])


def test_zero_ground_truth_normals_are_dropped_not_scored(tmp_path):
    """Query points whose ground-truth normal is zero are left out (and counted), not scored
    as 90-degree errors."""
    from hsurf.training.data.pcpnet import Shape

    points, normals = _sphere(2000, seed=6)
    queries = np.arange(0, 2000, 10)
    blanked = normals.copy()
    blanked[queries[:10]] = 0.0
    whole = evaluate_shape(Shape("s", points, normals, queries), pca_k=(32,), threads=1)
    cut = evaluate_shape(Shape("s", points, blanked, queries), pca_k=(32,), threads=1)
    assert (whole.dropped, cut.dropped) == (0, 10)
    np.testing.assert_array_equal(cut.query_indices, queries[10:])
    np.testing.assert_allclose(cut.errors["PCA k=32"], whole.errors["PCA k=32"][10:])


def test_non_finite_ground_truth_normals_are_dropped_like_zero_ones(tmp_path):
    """A NaN row in a .normals file (at a query point or not) loses that point, counted, not
    the whole run; training data stays strict. A .pidx that is a folder is an error."""
    from hsurf.training.data.pcpnet import PcpnetFormatError

    points, normals = _sphere(2000, seed=7)
    root = tmp_path / "pcpnet"
    queries = np.arange(0, 2000, 10)
    write_shape(root, "s", points, normals, queries)
    lines = (root / "s.normals").read_text().splitlines()
    for row in (0, 5):  # a query point and a point that is not one
        lines[row] = "nan nan nan"
    (root / "s.normals").write_text("\n".join(lines) + "\n")
    (root / "list.txt").write_text("s\n")
    result = evaluate(root, ["list"], pca_k=(32,), threads=1)
    done = result.shapes["s"]
    assert done.dropped == 1 and done.query_indices[0] == 10
    with pytest.raises(PcpnetFormatError, match="s.normals:1: non-finite value"):
        read_shape(root, "s")
    (root / "s.pidx").unlink()
    (root / "s.pidx").mkdir()
    with pytest.raises(PcpnetFormatError, match="s.pidx: is not a file"):
        read_shape(root, "s", finite_normals=False)


# ---------------------------------------------------------------------------
# Real data


def test_real_pcpnet_folder(tmp_path, capsys):
    real = shared_data("pcpnet_format")
    listing = tmp_path / "real.txt"
    listing.write_text("cube100k\n151A_100k_0005\nnot_in_the_folder\n")
    code = cli.main([
        "eval", str(real), "--lists", str(listing), "--threads", "1", "--max-queries", "300",
        "--json", str(tmp_path / "real.json"), "--quiet",
    ])
    out = capsys.readouterr().out
    assert code == 0
    assert "skipped: not_in_the_folder" in out
    assert ("all points used as queries (before the --max-queries subsample): "
            "cube100k, 151A_100k_0005") in out
    data = json.loads((tmp_path / "real.json").read_text())
    assert len(data["methods"]) == 4 and data["methods"][1:] == ["PCA k=32", "PCA k=64",
                                                                 "PCA k=128"]
    for shape in data["shapes"]:
        assert shape["queries"] == 300 and shape["points"] == 100_000
        for value in shape["rmse"].values():
            assert 0.0 < value < 45.0
