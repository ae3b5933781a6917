"""`hsurf train` / `hsurf export` on bad data, bad options and failures: a one-line error
naming the problem (exit 2), no traceback, no partial output, the last good checkpoint kept."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
torch.set_num_threads(1)

from hsurf import cli  # noqa: E402
from hsurf.training.config import ModelConfig  # noqa: E402
from hsurf.training.data.pcpnet import PcpnetFormatError, read_shape, write_shape  # noqa: E402
from hsurf.training.dataset import (  # noqa: E402
    DataConfig,
    TrainingStream,
    training_shape_names,
    validation_shape_names,
)
from hsurf.training.train import TrainConfig, Trainer, TrainingError  # noqa: E402

TINY = {"knn": 4, "rpe_knn": 4, "la_channels": 4, "la_growth": 4, "la_out_channels": 8,
        "shift_channels": [8, 8, 8], "code_channels": [8], "rpe_hidden": 4, "rpe_channels": 4,
        "fit_channels": 8, "fit_blocks": 1, "out_channels": 8}
MODEL = ModelConfig(patch_size=32, **TINY)
DATA = DataConfig(points_per_shape=600, pool_size=2, refresh_every=10**6, shapes_per_batch=2,
                  val_synthetic_shapes=1, val_queries=4)
TRAIN = TrainConfig(batch_size=4, total_patches=40, decay_every_patches=1000,
                    val_every_patches=10**6, threads=1)
NEW_RUN = ["--patch-size", "32", "--batch-size", "4", "--total-patches", "8",
           "--val-every-patches", "1000000", "--model-config", json.dumps(TINY),
           "--threads", "1", "--quiet"]


def sphere(count: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    points = np.random.default_rng(seed).normal(size=(count, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return points, points.copy()


def data_folder(root: Path, names: tuple[str, ...] = ("bunny100k",)) -> Path:
    for name in names:
        write_shape(root / "pcpnet_format", name, *sphere())
    return root


def edit_line(path: Path, row: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[row] = text
    path.write_text("\n".join(lines) + "\n")


def train(args: list[str], capsys) -> tuple[int, str]:
    code = cli.main(["train", *args])
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("run")
    Trainer(folder, MODEL, TRAIN, DATA).train(progress=False)
    return folder


# --------------------------------------------------------------------------- training data

def _pcpnet(root: Path) -> Path:
    return root / "pcpnet_format"


BROKEN_DATA = {  # case -> (make it broken, the file the error must name)
    "nan point": (lambda r: edit_line(_pcpnet(r) / "bunny100k.xyz", 99, "nan 0.1 0.2"),
                  "bunny100k.xyz:100: non-finite value"),
    "nan normal": (lambda r: edit_line(_pcpnet(r) / "bunny100k.normals", 99, "nan nan nan"),
                   "bunny100k.normals:100: non-finite value"),
    "short normals": (lambda r: write_shape(_pcpnet(r), "short", *sphere())
                      or (_pcpnet(r) / "short.normals").write_text("0 0 1\n"),
                      "short.normals: has 1 rows"),
    "empty xyz": (lambda r: (_pcpnet(r) / "bunny100k.xyz").write_text(""),
                  "bunny100k.xyz: contains no rows"),
    "xyz is a folder": (lambda r: ((_pcpnet(r) / "bunny100k.xyz").unlink(),
                                   (_pcpnet(r) / "bunny100k.xyz").mkdir()),
                        "bunny100k.xyz: is a folder"),
    "no normals": (lambda r: (_pcpnet(r) / "bunny100k.normals").unlink(),
                   "bunny100k.normals"),
    "zero normals": (lambda r: (_pcpnet(r) / "bunny100k.normals").write_text("0 0 0\n" * 300),
                     "bunny100k.normals:1: zero-length normal"),
    "too few points": (lambda r: write_shape(_pcpnet(r), "bunny100k", *sphere(10)),
                       "bunny100k.xyz: 10 points; a training shape"),
    "broken validation shape": (lambda r: ((_pcpnet(r) / "151A_100k_0.xyz").write_text("1 2\n"),
                                           (_pcpnet(r) / "151A_100k_0.normals").write_text(
                                               "0 0 1\n")),
                                "151A_100k_0.xyz:1: expected 3 values"),
    "garbage mesh": (lambda r: (r / "meshes" / "m.obj").write_text("not an obj file @@@\n"),
                     "m.obj: not a usable mesh"),
    "empty mesh": (lambda r: (r / "meshes" / "m.obj").write_text(""),
                   "m.obj: not a usable mesh"),
    "nan vertex": (lambda r: (r / "meshes" / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n"),
        "m.obj: not a usable mesh (mesh vertices contain non-finite"),
    "face index out of range": (lambda r: (r / "meshes" / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"), "m.obj: not a usable mesh"),
    "degenerate mesh": (lambda r: (r / "meshes" / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"),
        "m.obj: not a usable mesh (mesh has no triangle with positive area)"),
}


@pytest.mark.parametrize("case", sorted(BROKEN_DATA))
def test_broken_training_data_is_named_before_training(case, tmp_path, capsys):
    if "mesh" in case or "vertex" in case:
        pytest.importorskip("trimesh")
    data = data_folder(tmp_path / "data")
    (data / "meshes").mkdir()
    breaks, message = BROKEN_DATA[case]
    breaks(data)
    code, text = train(["--run-dir", str(tmp_path / "run"), "--data", str(data), *NEW_RUN],
                       capsys)
    assert code == 2, text
    assert "hsurf: error: " in text and message in text and "Traceback" not in text, text
    assert not (tmp_path / "run").exists()  # refused before training wrote anything


def test_meshes_without_trimesh_are_refused(tmp_path, monkeypatch, capsys):
    import sys

    data = tmp_path / "data"
    (data / "meshes").mkdir(parents=True)
    (data / "meshes" / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    monkeypatch.setitem(sys.modules, "trimesh", None)
    code, text = train(["--run-dir", str(tmp_path / "run"), "--data", str(data), *NEW_RUN],
                       capsys)
    assert code == 2 and "m.obj: reading mesh files needs trimesh" in text, text
    assert not (tmp_path / "run").exists()


def test_the_users_own_shapes_are_trained_on_and_reported(tmp_path, capsys):
    data = data_folder(tmp_path / "data", ("myshape",))
    code, text = train(["--run-dir", str(tmp_path / "run"), "--data", str(data), *NEW_RUN],
                       capsys)
    assert code == 0, text
    assert f"from {data.resolve()}, myshape; real validation shapes: none" in text
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["data_description"]["real_shapes"] == ["myshape"]
    session = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[0])
    assert session["real_shapes"] == ["myshape"] and session["validation_shapes"] == []


def test_the_validation_shape_and_its_variants_stay_out_of_training(tmp_path):
    data = data_folder(tmp_path, ("151A_100k_0", "151A_100k_0005", "myshape"))
    (data / "meshes").mkdir()
    (data / "meshes" / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (data / "meshes" / "m.mtl").write_text("")  # not a mesh
    config = DataConfig(data_dir=str(data))
    assert training_shape_names(config) == (["myshape"], ["m.obj"])
    assert validation_shape_names(config) == ["151A_100k_0"]
    from hsurf.errors import InputError

    with pytest.raises(InputError, match="151A_100k_0005 is held out for validation"):
        training_shape_names(DataConfig(data_dir=str(data), train_pcpnet=("151A_100k_0005",)))


def test_a_run_whose_named_shapes_are_missing_is_refused(tmp_path):
    """Checkpoints record the shapes by name (older ones always did): gone means refused."""
    from hsurf.errors import InputError

    config = DataConfig(data_dir=str(data_folder(tmp_path, ("myshape",))),
                        train_pcpnet=("bunny100k",), points_per_shape=600)
    with pytest.raises(InputError, match=r"bunny100k\.xyz"):
        TrainingStream(config, 32, np.random.default_rng(0))


def test_a_new_run_from_a_checkpoint_trains_on_every_shape_of_its_data(tmp_path, capsys):
    """A run started --from-checkpoint is a new run: it trains on the shapes in --data, not
    on the names its checkpoint recorded (every checkpoint before this change named its
    shapes: bunny100k, cube100k, stanford-bunny.obj), which failed or left shapes out."""
    old = tmp_path / "old"
    config = DataConfig(data_dir=str(data_folder(tmp_path / "d1")), points_per_shape=600,
                        train_pcpnet=("bunny100k",), train_meshes=(), pool_size=2,
                        refresh_every=10**6, shapes_per_batch=2, val_synthetic_shapes=1,
                        val_queries=4)
    Trainer(old, MODEL, TRAIN, config).train(progress=False)
    data = data_folder(tmp_path / "d2", ("mine", "yours"))
    code, text = train(["--run-dir", str(tmp_path / "new"), "--from-checkpoint",
                        str(old / "weights.pt"), "--data", str(data), "--total-patches", "48",
                        "--quiet"], capsys)
    assert code == 0 and f"from {data.resolve()}, mine, yours;" in text, text
    state = torch.load(tmp_path / "new" / "checkpoint.pt", weights_only=True)
    assert state["data_description"]["real_shapes"] == ["mine", "yours"]


def test_a_data_folder_without_training_shapes_is_refused(tmp_path, capsys):
    (tmp_path / "data" / "pcpnet_format").mkdir(parents=True)
    code, text = train(["--run-dir", str(tmp_path / "run"), "--data", str(tmp_path / "data"),
                        *NEW_RUN], capsys)
    assert code == 2 and "holds no training shape" in text, text


def test_resuming_after_the_data_folder_moved_is_refused(tmp_path, capsys):
    data = data_folder(tmp_path / "data", ("myshape",))
    run_dir = str(tmp_path / "run")
    assert train(["--run-dir", run_dir, "--data", str(data), *NEW_RUN], capsys)[0] == 0
    data.rename(tmp_path / "moved")
    code, text = train(["--run-dir", run_dir, "--total-patches", "16", "--quiet"], capsys)
    assert code == 2 and f"{data.resolve()}: the run's data folder" in text, text
    code, text = train(["--run-dir", run_dir, "--total-patches", "16", "--quiet",
                        "--data", str(tmp_path / "moved")], capsys)
    assert code == 0 and "myshape" in text, text


def test_zero_normals_are_refused_for_training_but_kept_for_evaluation(tmp_path):
    points, normals = sphere(20)
    normals[4] = 0.0
    write_shape(tmp_path, "s", points, normals)
    with pytest.raises(PcpnetFormatError, match=r"s\.normals:5: zero-length normal"):
        read_shape(tmp_path, "s")
    assert not read_shape(tmp_path, "s", finite_normals=False).normals[4].any()


# --------------------------------------------------------------------------- checkpoints

class _TouchOnLoad:
    """Unpickling this runs code: it creates the file `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_that_runs_code_is_refused(run, tmp_path, capsys):
    marker = tmp_path / "ran"
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save({**state, "history": [_TouchOnLoad(marker)]}, tmp_path / "evil.pt")
    code = cli.main(["export", str(tmp_path / "evil.pt"), "-o", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err
    assert code == 2 and "could run code" in err and "Traceback" not in err
    assert not marker.exists() and not (tmp_path / "m.onnx").exists()


def test_a_diverging_run_keeps_its_last_good_checkpoint(run, tmp_path):
    import shutil

    shutil.copytree(run, tmp_path / "run")
    saved = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    trainer = Trainer(tmp_path / "run", MODEL, TrainConfig.from_dict(
        {**TRAIN.to_dict(), "total_patches": 80}), DATA)
    trainer.load(tmp_path / "run" / "checkpoint.pt")
    step = trainer.optimizer.step

    def diverging_step(*args, **kwargs):
        step(*args, **kwargs)
        with torch.no_grad():
            for parameter in trainer.model.parameters():
                parameter.fill_(float("inf"))

    trainer.optimizer.step = diverging_step
    with pytest.raises(TrainingError, match="the loss became nan at step 12: training diverged"):
        trainer.train(progress=False)
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == saved


def test_a_checkpoint_with_non_finite_weights_is_refused(run, tmp_path, capsys):
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["model"] = {k: v * float("nan") if v.is_floating_point() else v
                      for k, v in state["model"].items()}
    torch.save(state, tmp_path / "nan.pt")
    code, text = train(["--run-dir", str(tmp_path / "run"), "--from-checkpoint",
                        str(tmp_path / "nan.pt"), "--quiet"], capsys)
    assert code == 2 and "its weights are not all finite" in text, text
    assert not (tmp_path / "run").exists()


def test_a_full_disk_keeps_the_previous_checkpoint(run, tmp_path, monkeypatch):
    import shutil

    shutil.copytree(run, tmp_path / "run")
    saved = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    trainer = Trainer(tmp_path / "run", MODEL, TRAIN, DATA)
    trainer.load(tmp_path / "run" / "checkpoint.pt")
    write_bytes = Path.write_bytes

    def half_then_full(self, data):
        write_bytes(self, bytes(data)[: len(data) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", half_then_full)
    with pytest.raises(TrainingError, match=r"checkpoint\.pt: writing failed: .*No space left"):
        trainer.save()
    monkeypatch.undo()
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "checkpoint.pt", "log.jsonl", "weights.pt"]  # no temporary file left
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == saved


def test_weights_beyond_float16_stay_finite_in_weights_pt(run, tmp_path):
    """weights.pt stores float16 where the values fit; a larger one (a BatchNorm variance,
    say) became inf, and the file was then refused as not finite."""
    trainer = Trainer(tmp_path / "run", MODEL, TRAIN, DATA)
    trainer.load(run / "checkpoint.pt")
    key, tensor = next((k, v) for k, v in trainer.model.state_dict().items()
                       if k.endswith("running_var"))
    tensor.fill_(1e6)
    trainer.save()
    stored = torch.load(tmp_path / "run" / "weights.pt", weights_only=True)["model"]
    assert stored[key].dtype == torch.float32 and bool((stored[key] == 1e6).all())
    assert sum(v.dtype == torch.float16 for v in stored.values()) > 10  # the rest compact
    Trainer(tmp_path / "again", MODEL, TRAIN, DATA).load(tmp_path / "run" / "weights.pt")


def test_a_killed_saves_temporaries_are_removed_by_the_next_run(run, tmp_path, capsys):
    """A save killed outright (SIGKILL) leaves its temporary file beside checkpoint.pt; the
    run's next session removes it (they were left forever, hundreds of MB each)."""
    import shutil

    shutil.copytree(run, tmp_path / "run")
    stale = [tmp_path / "run" / ".checkpoint.pt.k1ll3d.tmp.pt",
             tmp_path / "run" / ".weights.pt.x.tmp.pt"]
    for path in stale:
        path.write_bytes(b"partial")
    keep = tmp_path / "run" / "notes.tmp.pt"
    keep.write_bytes(b"the user's")
    code, text = train(["--run-dir", str(tmp_path / "run"), "--total-patches", "48",
                        "--threads", "1", "--quiet"], capsys)
    assert code == 0, text
    assert not any(path.exists() for path in stale) and keep.exists()


def test_seed_applies_to_a_new_run_from_a_checkpoint(run, tmp_path, capsys):
    states = {}
    for seed in ("11", "12", None):
        folder = tmp_path / f"s{seed}"
        extra = ["--seed", seed] if seed else []
        code, text = train(["--run-dir", str(folder), "--from-checkpoint",
                            str(run / "checkpoint.pt"), "--total-patches", "60", "--quiet",
                            *extra], capsys)
        assert code == 0, text
        states[seed] = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert states["11"]["train_config"]["seed"] == 11
    assert states["12"]["train_config"]["seed"] == 12
    assert states[None]["train_config"]["seed"] == TRAIN.seed  # the checkpoint's, going on
    assert not torch.equal(states["11"]["rng"]["torch"], states["12"]["rng"]["torch"])
    assert any(not torch.equal(a, b) for a, b in zip(
        states["11"]["model"].values(), states["12"]["model"].values(), strict=True))


def test_a_refused_checkpoint_creates_no_folder_and_a_short_message(run, tmp_path, capsys):
    code, text = train(["--run-dir", str(tmp_path / "run"), "--from-checkpoint",
                        str(run / "checkpoint.pt"), "--model-config", '{"fit_blocks": 2}',
                        "--quiet"], capsys)
    assert code == 2 and not (tmp_path / "run").exists()
    line = next(line for line in text.splitlines() if line.startswith("hsurf: error:"))
    assert "missing weights 14 (fitting.blocks.1." in line and ", ...)" in line
    assert len(line) < 400, line


# --------------------------------------------------------------------------- options

@pytest.mark.parametrize("extra, message", [
    (["--seed", "-1"], "--seed: expected an integer from 0 to 2**64 - 1"),
    (["--seed", str(10**23)], "--seed: expected an integer from 0 to 2**64 - 1"),
    (["--batch-size", "1"], "--batch-size: expected an integer >= 2"),
])
def test_bad_option_values_are_refused_by_the_parser(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--run-dir", str(tmp_path / "run"), *NEW_RUN, *extra])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("device", ["meta", "mps", "cuda:7"])
def test_devices_training_cannot_use_are_refused(device, tmp_path, capsys):
    code, text = train(["--run-dir", str(tmp_path / "run"), *NEW_RUN, "--device", device],
                       capsys)
    assert code == 2 and f"--device {device!r}" in text and "Traceback" not in text, text
    assert not (tmp_path / "run").exists()


def test_a_second_ctrl_c_outside_an_update_does_not_save(run, tmp_path, monkeypatch, capsys):
    import shutil

    shutil.copytree(run, tmp_path / "run")
    saved = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    next_batch = TrainingStream.next_batch

    def interrupted(self, batch_size):
        os.kill(os.getpid(), signal.SIGINT)  # the first: finish this step
        os.kill(os.getpid(), signal.SIGINT)  # the second, while the batch is made: stop now
        return next_batch(self, batch_size)

    monkeypatch.setattr(TrainingStream, "next_batch", interrupted)
    code, text = train(["--run-dir", str(tmp_path / "run"), "--total-patches", "400",
                        "--threads", "1", "--quiet"], capsys)
    assert code == 130 and "stopped at once" in text and "not saved" in text, text
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == saved


# --------------------------------------------------------------------------- export --data

@pytest.mark.parametrize("case, message", [
    ("missing", "no such folder"),
    ("tiny", "bunny100k.xyz: 10 points; the parity check needs at least 64"),
    ("nan", "bunny100k.xyz:3: non-finite value"),
    ("empty", "no shape in pcpnet_format/"),
])
def test_export_refuses_unusable_parity_data(case, message, run, tmp_path, capsys):
    data = tmp_path / "data"
    if case == "tiny":
        write_shape(data / "pcpnet_format", "bunny100k", *sphere(10))
    elif case == "nan":
        data_folder(data)
        edit_line(data / "pcpnet_format" / "bunny100k.xyz", 2, "nan 0 0")
    elif case == "empty":
        (data / "pcpnet_format").mkdir(parents=True)
    output = tmp_path / "m.onnx"
    code = cli.main(["export", str(run / "weights.pt"), "-o", str(output), "--data", str(data)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not output.exists()
