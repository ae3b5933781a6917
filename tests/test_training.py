"""Training pipeline: data stream, learning, checkpoints and resume, export with parity."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
torch.set_num_threads(1)  # tiny models; more threads only contend on a shared 2-core machine

import hsurf  # noqa: E402
from hsurf.training.config import ModelConfig  # noqa: E402
from hsurf.training.dataset import (  # noqa: E402
    VARIANTS,
    DataConfig,
    PoolMember,
    TrainingStream,
    build_validation_set,
    patch_batch,
)
from hsurf.training.loss import hsurf_loss  # noqa: E402
from hsurf.training.model import HSurfNet  # noqa: E402
from hsurf.training.train import (  # noqa: E402
    TrainConfig,
    Trainer,
    hardware_description,
    last_validation_at,
    learning_rate,
)

TINY = ModelConfig(patch_size=32, knn=8, rpe_knn=8, la_channels=8, la_growth=8,
                   la_out_channels=32, shift_channels=(32, 64, 64), code_channels=(64, 32),
                   rpe_hidden=16, rpe_channels=16, fit_channels=32, fit_blocks=1,
                   out_channels=32)
DATA = DataConfig(points_per_shape=3000, pool_size=3, refresh_every=3, shapes_per_batch=2,
                  val_synthetic_shapes=1, val_queries=8)


def test_stream_batches():
    stream = TrainingStream(DATA, 32, np.random.default_rng(0))
    patches, normals = stream.next_batch(10)
    assert patches.shape == (10, 32, 3) and normals.shape == (10, 3)
    assert patches.dtype == normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_training_patches_are_the_engine_patches():
    gen = np.random.default_rng(1)
    points = gen.normal(size=(2000, 3))
    world = points / np.linalg.norm(points, axis=1, keepdims=True)
    member = PoolMember("sphere", hsurf.Cloud(world), world.astype(np.float32))
    q = np.arange(0, 2000, 50)
    patches, local = patch_batch(member, q, 32)
    ref_patches, rot, _ = hsurf.extract_patches(world, q, 32)
    np.testing.assert_array_equal(patches, ref_patches)
    # ground truth in the patch frame maps back to the world normal: R @ n_local
    np.testing.assert_allclose(np.einsum("bik,bk->bi", rot, local), world[q], atol=1e-5)


def test_tuning_split_is_not_the_validation_split():
    from hsurf.training.dataset import tuning_clouds, validation_clouds

    tuning = tuning_clouds(DATA, shapes=2)
    assert len(tuning) == 2 * len(VARIANTS)
    assert {item.variant for item in tuning} == set(VARIANTS)
    assert all(item.shape.startswith("synthetic:") for item in tuning)
    again = tuning_clouds(DATA, shapes=2)
    for a, b in zip(tuning, again, strict=True):  # deterministic
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.queries, b.queries)
    held_out = validation_clouds(DATA)
    for item in tuning:
        assert not any(item.points.shape == v.points.shape and np.allclose(item.points, v.points)
                       for v in held_out)


def test_validation_set_has_every_variant():
    val = build_validation_set(DATA, 32)
    assert set(val.variants) == set(VARIANTS)
    for patches, normals in val.variants.values():
        assert patches.shape[1:] == (32, 3) and len(patches) == len(normals) == 8


def test_learning_rate_schedule():
    cfg = TrainConfig(lr=5e-4, lr_decay=0.2, decay_every_patches=100)
    assert learning_rate(cfg, 99) == pytest.approx(5e-4)
    assert learning_rate(cfg, 100) == pytest.approx(1e-4)
    assert learning_rate(cfg, 250) == pytest.approx(2e-5)


@pytest.mark.parametrize("bf16", [False, True], ids=["fp32", "bf16"])
def test_overfits_a_tiny_set_far_below_pca(bf16):
    # bf16: autocast of the forward pass as `hsurf train --bf16` does; it must learn as well.
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    stream = TrainingStream(DataConfig(points_per_shape=3000, pool_size=2, refresh_every=10**9,
                                       noise_levels=(0.012,), density_weights=(1, 0, 0)),
                            32, rng)
    patches, normals = stream.next_batch(24)
    x, n = torch.from_numpy(patches), torch.from_numpy(normals)
    model = HSurfNet(TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(300):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred, weights = model(x)
        loss, _ = hsurf_loss(pred.float(), weights.float(), x, n)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    with torch.no_grad():
        pred = model(x)[0].numpy()
    err = np.degrees(np.arccos(np.clip(np.abs(np.sum(pred * normals, axis=1)), 0, 1)))
    pca = np.degrees(np.arccos(np.clip(np.abs(normals[:, 2]), 0, 1)))
    rmse, pca_rmse = np.sqrt(np.mean(err**2)), np.sqrt(np.mean(pca**2))
    assert pca_rmse > 5.0
    assert rmse < 0.3 * pca_rmse, (rmse, pca_rmse)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(batch_size=8, total_patches=80, val_every_patches=40,
                      decay_every_patches=50, threads=1)
    trainer = Trainer(run, TINY, cfg, DATA)
    metrics = trainer.train(progress=False)
    return run, trainer, metrics


def test_training_writes_checkpoints_logs_and_validation(trained_run):
    run, trainer, metrics = trained_run
    assert trainer.patches_seen == 80 and trainer.step == 10
    assert (run / "checkpoint.pt").is_file() and (run / "weights.pt").is_file()
    assert {"clean", "noise_1.2%", "striped", "average"} <= set(metrics)
    lines = (run / "log.jsonl").read_text().splitlines()
    assert any('"validation"' in line for line in lines)
    weights = torch.load(run / "weights.pt", weights_only=False)
    assert weights["weights_only"] and "optimizer" not in weights
    assert all(v.dtype == torch.float16 for v in weights["model"].values()
               if v.is_floating_point())
    assert weights["model_config"] == TINY.to_dict()
    # The optimisation time is recorded per machine, and each call of train() logs a session.
    assert set(weights["hardware_seconds"]) == {hardware_description(trainer.device)}
    assert sum(weights["hardware_seconds"].values()) == pytest.approx(weights["wall_seconds"])
    sessions = [json.loads(line) for line in lines if '"session"' in line]
    assert len(sessions) == 1 and sessions[0]["step"] == 0
    assert sessions[0]["hardware"] == hardware_description(trainer.device)


@pytest.mark.parametrize("name", ["checkpoint.pt", "weights.pt"])
def test_resume_continues_the_run(trained_run, tmp_path, name):
    run, trainer, _ = trained_run
    cfg = TrainConfig.from_dict({**trainer.train_config.to_dict(), "total_patches": 96})
    resumed = Trainer(tmp_path, TINY, cfg, DATA)
    resumed.load(run / name)
    assert resumed.step == trainer.step and resumed.patches_seen == 80
    if name == "checkpoint.pt":
        weights = zip(resumed.model.state_dict().values(),
                      trainer.model.state_dict().values(), strict=True)
        for a, b in weights:
            torch.testing.assert_close(a, b)
        assert resumed.optimizer.state_dict()["state"]
    resumed.train(progress=False)
    assert resumed.patches_seen == 96 and resumed.step == 12
    # Both sessions' time is on this machine's account (the sum of the two runs' steps).
    assert sum(resumed.hardware_seconds.values()) == pytest.approx(resumed.wall_seconds)
    assert resumed.wall_seconds > trainer.wall_seconds


def test_export_parity_and_engine(trained_run, tmp_path):
    from hsurf.training.export import export_checkpoint

    run, _, _ = trained_run
    out = tmp_path / "tiny.onnx"
    report = export_checkpoint(run / "checkpoint.pt", out, name="tiny-test")
    assert "parity" in report and out.is_file()
    engine = hsurf.Engine(out, threads=1)
    meta = engine.metadata
    assert meta["hsurf.model_name"] == "tiny-test" and meta["hsurf.patch_size"] == "32"
    assert ModelConfig.from_dict(__import__("json").loads(meta["hsurf.config"])) == TINY
    assert int(meta["hsurf.bytes_per_patch"]) >= 0
    points = np.random.default_rng(0).normal(size=(500, 3))
    normals = engine.estimate(points)
    assert normals.shape == (500, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_export_runs_the_weights_at_another_patch_size(trained_run, tmp_path):
    import json

    from hsurf.training.export import export_checkpoint
    from hsurf.training.train import model_from_checkpoint

    run, _, _ = trained_run
    out = tmp_path / "at48.onnx"
    export_checkpoint(run / "checkpoint.pt", out, patch_size=48)
    engine = hsurf.Engine(out, threads=1)
    meta = engine.metadata
    assert meta["hsurf.patch_size"] == "48"
    assert json.loads(meta["hsurf.config"])["patch_size"] == 48
    assert json.loads(meta["hsurf.training"])["trained_patch_size"] == 32
    # The same weights in a network built for 48 points give the engine's normals.
    trained, _ = model_from_checkpoint(run / "checkpoint.pt")
    resized = HSurfNet(ModelConfig.from_dict({**TINY.to_dict(), "patch_size": 48})).eval()
    resized.load_state_dict(trained.state_dict())
    points = np.random.default_rng(1).normal(size=(400, 3)).astype(np.float32)
    cloud = hsurf.Cloud(points, threads=1)
    queries = np.arange(0, 400, 40)
    patches, rotations, _ = cloud.patches(queries, 48)
    with torch.no_grad():
        local = resized(torch.from_numpy(patches))[0].numpy()
    expected = np.einsum("bij,bj->bi", rotations, local)
    got = engine.estimate(cloud, indices=queries)
    cosine = np.abs(np.sum(expected * got, axis=1)) / np.linalg.norm(expected, axis=1)
    assert np.all(cosine > 1 - 1e-5)
    same = tmp_path / "at32.onnx"
    export_checkpoint(run / "checkpoint.pt", same, patch_size=32)
    assert "trained_patch_size" not in json.loads(
        hsurf.Engine(same, threads=1).metadata["hsurf.training"])


@pytest.mark.parametrize("size, message", [(30, "divisible by 4"), (16, "4 \\* knn"),
                                           (True, "must be an integer")])
def test_export_rejects_a_patch_size_the_model_cannot_run(trained_run, tmp_path, size,
                                                          message):
    from hsurf.training.export import export_checkpoint

    run, _, _ = trained_run
    with pytest.raises(hsurf.InputError, match=message):
        export_checkpoint(run / "checkpoint.pt", tmp_path / "bad.onnx", patch_size=size)
    assert not list(tmp_path.iterdir())


def test_export_checks_its_destination_before_the_work(trained_run, tmp_path, monkeypatch):
    from hsurf.training import export

    def no_work(*args, **kwargs):
        raise AssertionError("loaded the checkpoint before checking the output")

    monkeypatch.setattr(export, "model_from_checkpoint", no_work)
    run, _, _ = trained_run
    with pytest.raises(hsurf.PointCloudFileError, match="does not exist"):
        export.export_checkpoint(run / "checkpoint.pt", tmp_path / "no" / "m.onnx")
    with pytest.raises(hsurf.PointCloudFileError, match="is a folder"):
        export.export_checkpoint(run / "checkpoint.pt", tmp_path)


def test_export_refuses_a_model_that_fails_parity(trained_run, tmp_path, monkeypatch):
    from hsurf.training import export

    run, _, _ = trained_run
    monkeypatch.setattr(export, "PARITY_TOLERANCE", -1.0)
    out = tmp_path / "bad.onnx"
    with pytest.raises(export.ExportError, match="parity check failed"):
        export.export_checkpoint(run / "checkpoint.pt", out)
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("weighting", ["uniform", "merge"])
def test_point_head_trains_and_exports(tmp_path, weighting):
    from dataclasses import replace

    from hsurf.training.export import export_checkpoint

    cfg = replace(TINY, point_head=1)
    model = HSurfNet(cfg).eval()
    with torch.no_grad():
        normal, weights, points = model(torch.randn(2, 32, 3) * 0.3)
    assert points.shape == (2, 8, 3)
    torch.testing.assert_close(points.norm(dim=-1), torch.ones(2, 8))
    train_cfg = TrainConfig(batch_size=8, total_patches=32, val_every_patches=32, threads=1,
                            log_every_steps=1, point_loss_weighting=weighting)
    trainer = Trainer(tmp_path / "run", cfg, train_cfg, DATA)
    metrics = trainer.train(progress=False)
    log = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    steps = [r for r in map(json.loads, log) if r["kind"] == "train"]
    assert steps and all(np.isfinite(r["point_sin"]) for r in steps)
    assert "points:clean" in metrics and np.isfinite(metrics["points:clean"])
    assert np.isfinite(metrics["points_merged:clean"])
    out = tmp_path / "p2p.onnx"
    export_checkpoint(tmp_path / "run" / "checkpoint.pt", out)
    engine = hsurf.Engine(out)
    assert engine.metadata["hsurf.point_normals"] == "8"


def test_point_head_can_start_from_a_run_without_it(trained_run, tmp_path):
    from dataclasses import replace

    run, trainer, _ = trained_run
    resumed = Trainer(tmp_path, replace(TINY, point_head=1), trainer.train_config, DATA)
    resumed.load(run / "checkpoint.pt")
    for key, value in trainer.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value)


def test_resuming_with_another_patch_size_records_a_new_stage(trained_run, tmp_path):
    """The layers are per point and per pair, so a run may go on at another patch size; the
    checkpoint then lists both stages, each with where it began."""
    from dataclasses import replace

    run, trainer, _ = trained_run
    assert trainer.stages == [{"from_step": 0, "from_patches": 0,
                               "model_config": TINY.to_dict(),
                               "schedule": trainer.stages[0]["schedule"],
                               "density_weights": list(DATA.density_weights)}]
    same = Trainer(tmp_path / "same", TINY, trainer.train_config, DATA)
    same.load(run / "weights.pt")
    assert same.stages == trainer.stages
    wider = replace(TINY, patch_size=48)
    cfg = TrainConfig.from_dict({**trainer.train_config.to_dict(), "total_patches": 120})
    grown = Trainer(tmp_path / "grown", wider, cfg, DATA)
    grown.load(run / "checkpoint.pt")
    for key, value in trainer.model.state_dict().items():
        torch.testing.assert_close(grown.model.state_dict()[key], value)
    grown.train(progress=False)
    state = torch.load(tmp_path / "grown" / "weights.pt", weights_only=False)
    assert [(s["from_patches"], s["model_config"]["patch_size"]) for s in state["stages"]] == [
        (0, 32), (80, 48)]
    assert state["stages"][1]["schedule"]["total_patches"] == 120
    assert state["history"][-1]["patch_size"] == 48


def test_last_validation_at_each_patch_size():
    """Records carry their patch size; older ones are placed by the stage they fell in."""
    stages = [{"from_step": 0, "from_patches": 0, "model_config": {"patch_size": 256}},
              {"from_step": 10, "from_patches": 320, "model_config": {"patch_size": 512}}]
    history = [{"patches_seen": 160}, {"patches_seen": 320}, {"patches_seen": 480},
               {"patches_seen": 640, "patch_size": 512}, {"patches_seen": 800, "patch_size": 256}]
    state = {"stages": stages, "history": history}
    assert last_validation_at(state, 256) is history[4]
    assert last_validation_at(state, 512) is history[3]
    state["history"] = history[:3]
    assert last_validation_at(state, 256) is history[1]  # at 320 the second stage had not begun
    assert last_validation_at(state, 512) is history[2]
    assert last_validation_at(state, 700) is None
    assert last_validation_at({"stages": stages, "history": []}, 256) is None


def test_weight_average_is_kept_resumed_validated_and_exported(trained_run, tmp_path):
    from dataclasses import replace

    from hsurf.training.export import export_checkpoint
    from hsurf.training.train import load_checkpoint, model_from_checkpoint

    run, trainer, _ = trained_run
    decay = 0.5
    cfg = TrainConfig.from_dict({**trainer.train_config.to_dict(), "total_patches": 112,
                                 "ema_decay": decay, "val_every_patches": 16})
    # The update rule, step by step, from the weights where averaging began.
    probe = Trainer(tmp_path / "probe", TINY, cfg, DATA)
    probe.load(run / "checkpoint.pt")
    assert probe.stages[-1]["schedule"]["ema_decay"] == decay  # switching it on is a stage
    start = {k: v.clone().float() for k, v in probe.model.state_dict().items()}
    probe.update_average()
    for key, value in probe.average.items():
        torch.testing.assert_close(value.float(), start[key])
    with torch.no_grad():
        for param in probe.model.parameters():
            param.add_(1.0)
    probe.update_average()
    name = next(k for k, _ in probe.model.named_parameters())
    torch.testing.assert_close(probe.average[name], start[name] + (1 - decay))

    first = Trainer(tmp_path / "a", TINY, cfg, DATA)
    first.load(run / "checkpoint.pt")
    metrics = first.train(progress=False)
    since = trainer.step + 1  # the average starts from the weights after the first step
    assert first.average_since_step == since
    assert "average:average" in metrics and "average:clean" in metrics
    latest = first.model.state_dict()
    assert any(not torch.equal(first.average[k], latest[k].float()) for k in latest
               if latest[k].is_floating_point())
    for file in ("checkpoint.pt", "weights.pt"):
        state = load_checkpoint(tmp_path / "a" / file)
        assert state["average"] == {"ema_decay": decay, "since_step": since}
        assert state["model_average"].keys() == state["model"].keys()

    # Resuming keeps the average; "auto" exports it, "latest" the last step's weights.
    resumed = Trainer(tmp_path / "b", TINY, TrainConfig.from_dict(
        {**cfg.to_dict(), "total_patches": 120}), DATA)
    resumed.load(tmp_path / "a" / "checkpoint.pt")
    for key, value in first.average.items():
        torch.testing.assert_close(resumed.average[key], value)
    # ... but not into another model: at another patch size the average starts afresh.
    grown = Trainer(tmp_path / "c", replace(TINY, patch_size=40), cfg, DATA)
    grown.load(tmp_path / "a" / "checkpoint.pt")
    assert grown.average is None
    model, state = model_from_checkpoint(tmp_path / "a" / "checkpoint.pt")
    assert state["exported_weights"] == "average"
    torch.testing.assert_close(model.state_dict()[name], first.average[name])
    model, state = model_from_checkpoint(tmp_path / "a" / "checkpoint.pt", "latest")
    torch.testing.assert_close(model.state_dict()[name], latest[name])
    with pytest.raises(ValueError, match="no weight average"):
        model_from_checkpoint(run / "checkpoint.pt", "average")
    with pytest.raises(ValueError, match="weights must be one of"):
        model_from_checkpoint(run / "checkpoint.pt", "mean")
    out = tmp_path / "avg.onnx"
    export_checkpoint(tmp_path / "a" / "checkpoint.pt", out, name="tiny-average")
    training = __import__("json").loads(hsurf.Engine(out, threads=1).metadata["hsurf.training"])
    assert training["weights"] == "average"
    assert training["average"] == {"ema_decay": decay, "since_step": since}


def test_resuming_an_unchanged_run_adds_no_stage(trained_run, tmp_path):
    run, trainer, _ = trained_run
    same = Trainer(tmp_path, TINY, trainer.train_config, DATA)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    # A checkpoint from before ema_decay and the stages' data mix: its stage lacks both.
    for stage in state["stages"]:
        stage["schedule"].pop("ema_decay")
        stage.pop("density_weights")
    torch.save(state, tmp_path / "old.pt")
    same.load(tmp_path / "old.pt")
    assert len(same.stages) == 1


def test_cli_resume_can_set_the_density_weights(trained_run, tmp_path, capsys):
    """--density-weights changes the mix of density variants a resumed run trains on, and the
    change is a new stage; without the flag a resumed run keeps its mix."""
    import shutil

    from hsurf import cli
    from hsurf.training.train import load_checkpoint

    run, _, _ = trained_run
    shutil.copy(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    before = load_checkpoint(tmp_path / "checkpoint.pt")
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "88",
                     "--density-weights", "0.2", "0.3", "0.5", "--threads", "1",
                     "--quiet"]) == 0
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert tuple(state["data_config"]["density_weights"]) == (0.2, 0.3, 0.5)
    assert len(state["stages"]) == len(before["stages"]) + 1
    assert state["stages"][-1]["density_weights"] == [0.2, 0.3, 0.5]
    assert state["stages"][-1]["from_patches"] == before["patches_seen"]
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "96",
                     "--threads", "1", "--quiet"]) == 0
    again = load_checkpoint(tmp_path / "checkpoint.pt")
    assert tuple(again["data_config"]["density_weights"]) == (0.2, 0.3, 0.5)
    assert again["stages"][-1]["density_weights"] == [0.2, 0.3, 0.5]
    for bad in (["0", "0", "0"], ["-1", "1", "1"], ["nan", "1", "1"], ["1", "1"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["train", "--run-dir", str(tmp_path), "--density-weights", *bad])
        assert exit_info.value.code == 2
    assert "at least one weight must be above 0" in capsys.readouterr().err


def test_density_weights_choose_the_training_clouds():
    """With all weight on the striped variant every pool member is a striped cloud."""
    from dataclasses import replace

    stream = TrainingStream(replace(DATA, density_weights=(0.0, 0.0, 1.0)), 32,
                            np.random.default_rng(0))
    for _ in range(4):
        stream.next_batch(4)
    assert [member.label.rsplit("/", 1)[1] for member in stream.pool] == ["striped"] * 3


def test_cli_resume_can_switch_to_bf16(trained_run, tmp_path, monkeypatch, capsys):
    import shutil

    from hsurf import cli
    from hsurf.training import precision
    from hsurf.training.train import load_checkpoint

    run, trainer, _ = trained_run
    assert not trainer.train_config.bf16
    shutil.copy(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    # On a CPU without bfloat16 instructions the run goes on, with a warning.
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "88", "--bf16",
                     "--threads", "1", "--quiet"]) == 0
    assert "no bfloat16 instructions" in capsys.readouterr().err
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["patches_seen"] == 88 and state["train_config"]["bf16"] is True
    # Resuming without the flag keeps the run's setting; with bf16 hardware, no warning.
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: True)
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "96",
                     "--threads", "1", "--quiet"]) == 0
    assert "bfloat16" not in capsys.readouterr().err
    assert load_checkpoint(tmp_path / "checkpoint.pt")["train_config"]["bf16"] is True


def test_cli_resume_can_start_a_weight_average(trained_run, tmp_path, capsys):
    import shutil

    from hsurf import cli
    from hsurf.training.train import TrainConfig, load_checkpoint

    run, _, _ = trained_run
    shutil.copy(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    for bad in ("1.5", "-0.1", "nan", "x"):
        with pytest.raises(SystemExit):
            cli.main(["train", "--run-dir", str(tmp_path), "--ema-decay", bad, "--quiet"])
        assert f"--ema-decay: expected a number in [0, 1), got '{bad}'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "88",
                     "--ema-decay", "0.9", "--threads", "1", "--quiet"]) == 0
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["train_config"]["ema_decay"] == 0.9 and "model_average" in state
    out = tmp_path / "latest.onnx"
    assert cli.main(["export", str(tmp_path / "checkpoint.pt"), "-o", str(out),
                     "--weights", "latest"]) == 0
    import json

    assert json.loads(hsurf.Engine(out, threads=1).metadata["hsurf.training"])["weights"] == \
        "latest"


def test_cli_resume_can_set_the_point_loss_weight(trained_run, tmp_path, capsys):
    import shutil

    from hsurf import cli
    from hsurf.training.train import TrainConfig, load_checkpoint

    run, trainer, _ = trained_run
    assert trainer.train_config.point_loss_weight == 1.0
    shutil.copy(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "88",
                     "--point-loss-weight", "3", "--threads", "1", "--quiet"]) == 0
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["patches_seen"] == 88 and state["train_config"]["point_loss_weight"] == 3.0
    assert [st["schedule"]["point_loss_weight"] for st in state["stages"]][-2:] == [1.0, 3.0]
    # Resuming without the flag keeps the run's setting.
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "96",
                     "--threads", "1", "--quiet"]) == 0
    assert load_checkpoint(tmp_path / "checkpoint.pt")["train_config"]["point_loss_weight"] == 3.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="point_loss_weight"):
            TrainConfig(point_loss_weight=bad)
    for text in ("-1", "nan", "inf", "x"):
        with pytest.raises(SystemExit):
            cli.main(["train", "--run-dir", str(tmp_path), "--point-loss-weight", text])
        assert (f"--point-loss-weight: expected a finite number >= 0, got '{text}'"
                in capsys.readouterr().err)


def test_training_loss_weights_the_point_head_term():
    from hsurf.training.train import point_sin_loss, training_loss

    torch.manual_seed(0)
    patches = torch.randn(4, 32, 3)
    normals = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    points = torch.nn.functional.normalize(torch.randn(4, 8, 3), dim=-1)
    outputs = (torch.nn.functional.normalize(torch.randn(4, 3), dim=-1), torch.rand(4, 8),
               torch.nn.functional.normalize(torch.randn(4, 8, 3), dim=-1))
    base, _ = training_loss(outputs[:2], patches, normals)
    for weight in (0.0, 1.0, 3.0):
        loss, parts = training_loss(outputs, patches, normals, points, weight)
        expected = base + weight * 0.1 * point_sin_loss(outputs[2], points)
        torch.testing.assert_close(loss, expected)
        assert "point_sin" in parts


def test_merge_weighting_weighs_the_point_head_term_as_fast_mode_merges():
    from hsurf.training.train import (
        merge_weights,
        merge_weights_torch,
        point_sin_loss,
        training_loss,
    )

    torch.manual_seed(0)
    raw = torch.randn(4, 32, 3)
    order = torch.argsort(torch.linalg.vector_norm(raw, dim=-1), dim=1)
    patches = torch.gather(raw, 1, order.unsqueeze(-1).expand(-1, -1, 3))  # sorted, as patches
    normals = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    truth = torch.nn.functional.normalize(torch.randn(4, 8, 3), dim=-1)
    # Predictions exact at the 4 points nearest the seed, wrong (90 degrees) at the other 4.
    wrong = torch.nn.functional.normalize(torch.cross(truth, torch.randn(4, 8, 3), dim=-1), dim=-1)
    pred = torch.cat([truth[:, :4], wrong[:, 4:]], dim=1)
    outputs = (torch.nn.functional.normalize(torch.randn(4, 3), dim=-1), torch.rand(4, 8), pred)

    weights = merge_weights_torch(patches[:, :8])
    np.testing.assert_allclose(weights.numpy(), merge_weights(patches[:, :8].numpy()), rtol=1e-6)
    assert bool((weights[:, :-1] >= weights[:, 1:]).all()) and bool((weights > 0).all())
    base, _ = training_loss(outputs[:2], patches, normals)
    uniform, parts_u = training_loss(outputs, patches, normals, truth, 1.0, "uniform")
    merged, parts_m = training_loss(outputs, patches, normals, truth, 1.0, "merge")
    torch.testing.assert_close(parts_u["point_sin"], torch.tensor(0.5))
    # Merge weighting: sum(w * sin) / sum(w), here the far points' share of the weight.
    share = weights[:, 4:].sum() / weights.sum()
    torch.testing.assert_close(parts_m["point_sin"], share)
    torch.testing.assert_close(merged, base + 0.1 * share)
    assert float(share) < 0.5  # the far points count less than alike
    torch.testing.assert_close(point_sin_loss(pred, truth, torch.ones(4, 8)),
                               point_sin_loss(pred, truth))
    # A patch whose points all sit on the seed weighs them alike, without NaN.
    assert bool((merge_weights_torch(torch.zeros(2, 8, 3)) == 1.0).all())


def test_training_patches_are_sorted_by_distance_to_the_seed():
    # The merge weighting takes r as the M-th point's distance: it needs sorted patches.
    stream = TrainingStream(DATA, 32, np.random.default_rng(5))
    patches = stream.next_batch(12)[0]
    d = np.linalg.norm(patches, axis=-1)
    assert np.all(np.diff(d, axis=1) >= -1e-6)


def test_cli_point_loss_weighting_is_recorded_and_kept_on_resume(trained_run, tmp_path, capsys):
    import shutil

    from hsurf import cli
    from hsurf.training.train import TrainConfig, load_checkpoint

    run, trainer, _ = trained_run
    assert trainer.train_config.point_loss_weighting == "uniform"
    shutil.copy(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "88",
                     "--point-loss-weighting", "merge", "--threads", "1", "--quiet"]) == 0
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["train_config"]["point_loss_weighting"] == "merge"
    assert [st["schedule"]["point_loss_weighting"] for st in state["stages"]][-1] == "merge"
    assert cli.main(["train", "--run-dir", str(tmp_path), "--total-patches", "96",
                     "--threads", "1", "--quiet"]) == 0
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["patches_seen"] == 96 and state["train_config"]["point_loss_weighting"] == "merge"
    with pytest.raises(ValueError, match="point_loss_weighting must be one of uniform, merge"):
        TrainConfig(point_loss_weighting="gaussian")
    with pytest.raises(SystemExit):
        cli.main(["train", "--run-dir", str(tmp_path), "--point-loss-weighting", "gaussian"])
    assert "--point-loss-weighting: invalid choice: 'gaussian'" in capsys.readouterr().err


def test_seed_point_targets_repeat_the_seed_normal_over_the_point_head():
    from hsurf.training.train import seed_point_targets

    normals = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    seed, weights = torch.zeros(4, 3), torch.zeros(4, 8)
    targets = seed_point_targets((seed, weights, torch.zeros(4, 8, 3)), normals)
    assert targets.shape == (4, 8, 3)
    for m in range(8):
        assert torch.equal(targets[:, m], normals)
    assert seed_point_targets((seed, weights), normals) is None  # no point head


def test_validation_weighs_point_errors_as_fast_mode_merges_them():
    from hsurf.training.dataset import ValidationSet
    from hsurf.training.train import evaluate, merge_weights

    gen = np.random.default_rng(5)
    patches = gen.normal(size=(3, 6, 3)).astype(np.float32)
    patches[:, 0] = 0.0
    order = np.argsort(np.linalg.norm(patches, axis=-1), axis=1)
    patches = np.take_along_axis(patches, order[..., None], axis=1)
    weights = merge_weights(patches[:, :4])
    d = np.linalg.norm(patches[:, :4], axis=-1)
    np.testing.assert_allclose(weights, np.exp(-2 * (d / d[:, -1:]) ** 2), rtol=1e-6)
    assert np.all(weights[:, 0] == 1.0) and np.allclose(weights[:, -1], np.exp(-2.0))
    assert np.all(merge_weights(np.zeros((1, 4, 3))) == 1.0)  # all at the seed: no 0 / 0

    class Constant(torch.nn.Module):  # predicts +z everywhere
        def forward(self, x):
            b = x.shape[0]
            z = torch.tensor([0.0, 0.0, 1.0]).expand(b, 3)
            return z, torch.ones(b, x.shape[1]), z[:, None].expand(b, 4, 3)

    # Point j of each patch has a truth tilted by j * 10 degrees from +z: error j * 10.
    tilt = np.radians(10.0 * np.arange(4))
    truth = np.stack([np.sin(tilt), np.zeros(4), np.cos(tilt)], axis=-1)
    point_truth = np.broadcast_to(truth, (3, 4, 3)).astype(np.float32)
    seed_truth = np.tile([0.0, 0.0, 1.0], (3, 1)).astype(np.float32)
    validation = ValidationSet({"clean": (patches, seed_truth)}, ["s"], {"clean": point_truth})
    out = evaluate(Constant(), validation, torch.device("cpu"))
    errors = np.broadcast_to(10.0 * np.arange(4), (3, 4))
    np.testing.assert_allclose(out["points:clean"], np.sqrt(np.mean(errors**2)), rtol=1e-4)
    np.testing.assert_allclose(out["points_merged:clean"],
                               np.sqrt(np.sum(weights * errors**2) / np.sum(weights)), rtol=1e-4)
    assert out["points_merged:clean"] < out["points:clean"]  # far points count less
    assert out["clean"] < 1e-3


# --- hsurf train: stopping and refusing ------------------------------------------------------


def _copy_run(trained_run, folder):
    import shutil

    run, _, _ = trained_run
    shutil.copy(run / "checkpoint.pt", folder / "checkpoint.pt")
    return folder


def _interrupt_in_update(monkeypatch, signals: int) -> None:
    """Sends `signals` SIGINTs from inside the weight update of the run's next step: the middle
    of an optimisation step, where an immediate KeyboardInterrupt left a half-updated state."""
    import os
    import signal

    original = Trainer.update_average
    sent = []

    def update(self):
        if not sent:
            sent.append(True)
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGINT)
        original(self)

    monkeypatch.setattr(Trainer, "update_average", update)


def test_ctrl_c_lets_the_training_step_finish_then_saves(trained_run, tmp_path, monkeypatch,
                                                         capsys):
    from hsurf import cli
    from hsurf.training.train import load_checkpoint

    run = _copy_run(trained_run, tmp_path)
    before = load_checkpoint(run / "checkpoint.pt")
    _interrupt_in_update(monkeypatch, signals=1)
    assert cli.main(["train", "--run-dir", str(run), "--total-patches", "400", "--threads",
                     "1", "--quiet"]) == 130
    assert "stopping after this training step" in capsys.readouterr().err
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["step"] == before["step"] + 1  # the step in progress, and no further
    assert state["patches_seen"] == before["patches_seen"] + 8
    adam = {int(s["step"]) for s in state["optimizer"]["state"].values()}
    assert adam == {state["step"]}  # every parameter updated as often as the count says


def test_second_ctrl_c_stops_at_once_without_saving(trained_run, tmp_path, monkeypatch, capsys):
    from hsurf import cli

    run = _copy_run(trained_run, tmp_path)
    saved = (run / "checkpoint.pt").read_bytes()
    _interrupt_in_update(monkeypatch, signals=2)
    assert cli.main(["train", "--run-dir", str(run), "--total-patches", "400", "--threads",
                     "1", "--quiet"]) == 130
    assert "not saved" in capsys.readouterr().err
    assert (run / "checkpoint.pt").read_bytes() == saved


def test_ctrl_c_during_validation_drops_it_and_saves(trained_run, tmp_path, monkeypatch,
                                                    capsys):
    """A validation takes minutes on a CPU: the first Ctrl-C must not wait for it."""
    import os
    import signal

    from hsurf import cli
    from hsurf.training import train as train_module
    from hsurf.training.train import load_checkpoint

    run = _copy_run(trained_run, tmp_path)
    before = load_checkpoint(run / "checkpoint.pt")
    original = train_module.evaluate
    batches_after_signal = []

    def evaluate(model, validation, device, batch_size=64, should_stop=None):
        os.kill(os.getpid(), signal.SIGINT)

        def counted() -> bool:
            stop = should_stop()
            batches_after_signal.append(not stop)
            return stop

        return original(model, validation, device, batch_size, should_stop=counted)

    monkeypatch.setattr(train_module, "evaluate", evaluate)
    assert cli.main(["train", "--run-dir", str(run), "--total-patches", "400", "--threads",
                     "1", "--quiet"]) == 130
    assert batches_after_signal == [False]  # stopped before its first batch
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["patches_seen"] == 120  # the first validation point after 80, then no step
    assert state["step"] == before["step"] + 5
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert not [r for r in records if r["kind"] == "validation" and r["patches_seen"] > 80]


def test_train_refuses_what_it_would_silently_get_wrong(trained_run, tmp_path, capsys):
    from hsurf import cli

    run = _copy_run(trained_run, tmp_path)
    saved = (run / "checkpoint.pt").read_bytes()
    base = ["train", "--run-dir", str(run), "--total-patches", "88", "--threads", "1",
            "--quiet"]
    cases = [
        (["--from-checkpoint", str(run / "checkpoint.pt")], "already holds a run"),
        (["--batch-size", "4"], "--batch-size 4: the run in"),
        (["--patch-size", "64"], "--model-config"),
        (["--seed", "5"], "--seed 5"),
        (["--model-config", "{patch_size: 64}"], "--model-config: not valid JSON"),
        (["--model-config", "[1, 2]"], "expected a JSON object"),
        (["--model-config", '{"bogus": 1}'], "unknown ModelConfig keys"),
        (["--model-config", '{"la_channels": 4}'], "do not fit this model configuration"),
        (["--data", str(tmp_path / "nowhere")], "no such folder"),
        (["--data", str(tmp_path)], "neither pcpnet_format/ nor meshes/"),
        (["--device", "nodev"], "--device 'nodev'"),
    ]
    for extra, message in cases:
        assert cli.main(base + extra) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert (run / "checkpoint.pt").read_bytes() == saved
    # The same values as the run's are fine.
    assert cli.main(base + ["--batch-size", "8", "--patch-size", "32", "--seed", "0"]) == 0


def test_checkpoints_that_are_not_ours(tmp_path):
    from hsurf.errors import InputError
    from hsurf.training.train import load_checkpoint, model_from_checkpoint

    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(300))
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save({"a": 1}, tmp_path / "other.pt")
    for name, message in [("random.pt", "not an hsurf training checkpoint"),
                          ("empty.pt", "not an hsurf training checkpoint"),
                          ("other.pt", "not an hsurf training checkpoint"),
                          ("missing.pt", "no such file")]:
        with pytest.raises(InputError, match=message):
            load_checkpoint(tmp_path / name)
        with pytest.raises(InputError, match=message):
            model_from_checkpoint(tmp_path / name)


def test_damaged_checkpoints_are_named_not_tracebacks(trained_run, tmp_path, capsys):
    """Our format tag with missing or mismatched content: a one-line InputError (exit 2 from
    hsurf export), not a KeyError or a state-dict traceback."""
    from hsurf import cli
    from hsurf.errors import InputError
    from hsurf.training.train import model_from_checkpoint

    run, _, _ = trained_run
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    torch.save({"format": state["format"]}, tmp_path / "tag_only.pt")
    cut = dict(state, model={k: v for k, v in list(state["model"].items())[1:]})
    cut.pop("model_average", None)
    torch.save(cut, tmp_path / "cut.pt")
    for name, message in [("tag_only.pt", "a damaged hsurf checkpoint: it has no 'model_config'"),
                          ("cut.pt", "its 'model' weights do not fit its model configuration")]:
        with pytest.raises(InputError, match=message):
            model_from_checkpoint(tmp_path / name)
        assert cli.main(["export", str(tmp_path / name), "-o", str(tmp_path / "m.onnx")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("hsurf: error: ") and message in err and "Traceback" not in err
        assert not (tmp_path / "m.onnx").exists()
