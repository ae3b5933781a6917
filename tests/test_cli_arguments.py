"""Every command refuses a bad numeric option in argparse: exit code 2, the option named."""

import pytest

from hsurf import cli

# (command line, option that must be named); each value is out of range or not a number.
BAD_OPTIONS = [
    (["normals", "in.xyz", "-o", "out.xyz", "--threads", "0"], "--threads"),
    (["normals", "in.xyz", "-o", "out.xyz", "--fast-smoothing", "-1"], "--fast-smoothing"),
    (["normals", "in.xyz", "-o", "out.xyz", "--memory-budget", "nan"], "--memory-budget"),
    (["eval", "folder", "--lists", "a", "--threads", "0"], "--threads"),
    (["eval", "folder", "--lists", "a", "--fast-smoothing", "-3"], "--fast-smoothing"),
    (["eval", "folder", "--lists", "a", "--fast-smoothing-min", "x"], "--fast-smoothing-min"),
    (["eval", "folder", "--lists", "a", "--pca-k", "32", "0"], "--pca-k"),
    (["eval", "folder", "--lists", "a", "--max-queries", "0"], "--max-queries"),
    (["demo", "--threads", "-2"], "--threads"),
    (["export", "w.pt", "-o", "m.onnx", "--patch-size", "0"], "--patch-size"),
    (["export", "w.pt", "-o", "m.onnx", "--chunk", "-1"], "--chunk"),
    (["train", "--run-dir", "r", "--batch-size", "0"], "--batch-size"),
    (["train", "--run-dir", "r", "--total-patches", "-5"], "--total-patches"),
    (["train", "--run-dir", "r", "--decay-every-patches", "0"], "--decay-every-patches"),
    (["train", "--run-dir", "r", "--val-every-patches", "1.5"], "--val-every-patches"),
    (["train", "--run-dir", "r", "--threads", "0"], "--threads"),
    (["train", "--run-dir", "r", "--max-minutes", "-1"], "--max-minutes"),
]


@pytest.mark.parametrize("argv, option", BAD_OPTIONS,
                         ids=[" ".join(a[:1] + a[-2:]) for a, _ in BAD_OPTIONS])
def test_bad_numeric_option_is_refused_by_name(argv, option, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written, and nothing is read from here
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "expected a" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, dest, value", [
    (["eval", "folder", "--lists", "a", "--fast-smoothing", "0"], "fast_smoothing", 0),
    (["eval", "folder", "--lists", "a", "--fast-smoothing-min", "0"], "fast_smoothing_min", 0),
    (["normals", "in.xyz", "-o", "o.xyz", "--fast-smoothing", "0"], "fast_smoothing", 0),
    (["export", "w.pt", "-o", "m.onnx", "--chunk", "0"], "chunk", 0),
    (["train", "--run-dir", "r", "--max-minutes", "0.5"], "max_minutes", 0.5),
    (["eval", "folder", "--lists", "a", "--pca-k", "16", "256"], "pca_k", [16, 256]),
])
def test_values_in_range_are_parsed(argv, dest, value):
    """Zero passes where it turns a feature off; values come back as numbers."""
    assert getattr(cli.build_parser().parse_args(argv), dest) == value
