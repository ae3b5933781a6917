"""``hsurf train``: start or resume a training run in a run folder."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

from ..errors import InputError
from .config import ModelConfig
from .dataset import DataConfig
from .memory import retain_freed_memory
from .precision import slow_bf16_warning
from .train import TrainConfig, Trainer, load_checkpoint

#: `hsurf train` defaults for a new run (a resumed run keeps its own).
DEFAULT_PATCH_SIZE = 700
DEFAULT_BATCH_SIZE = 32


class _StopOnSignal:
    """SIGINT / SIGTERM handler: the first signal lets the training step in progress finish
    (the run then saves its checkpoints and exits as interrupted), a second stops at once
    without saving (the last checkpoint saved stays)."""

    def __init__(self) -> None:
        self.trainer: Trainer | None = None
        self.signals = 0

    def __call__(self, signum: int, frame: object) -> None:
        self.signals += 1
        if self.trainer is None or self.signals > 1:
            if self.trainer is not None:
                self.trainer.skip_saving_on_exit()
            raise KeyboardInterrupt(f"signal {signum}")
        self.trainer.request_stop()
        print("stopping after this training step (a second Ctrl-C stops at once, without "
              "saving)", file=sys.stderr, flush=True)


def run_training(args: argparse.Namespace) -> int:
    # A background job (`nohup ... &`) starts with SIGINT ignored: restore Ctrl-C, and let
    # SIGTERM stop the run the same way, so either one saves the checkpoints before exiting.
    # The caller's handlers come back afterwards (hsurf.cli.main may run inside a program).
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    handler = _StopOnSignal()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    try:
        return _run(args, handler)
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _json_fields(text: str | None, option: str) -> dict:
    """The JSON object `text` of a command-line option; InputError naming it otherwise."""
    if not text:
        return {}
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{option}: not valid JSON ({exc}): {text!r}") from None
    if not isinstance(fields, dict):
        raise InputError(f"{option}: expected a JSON object such as '{{\"patch_size\": 512}}', "
                         f"got {text!r}")
    return fields


def _model_config(fields: dict, option: str) -> ModelConfig:
    try:
        return ModelConfig.from_dict(fields)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{option}: {exc}") from None


def _check_device(name: str) -> None:
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"--device {name!r}: {exc}") from None
    if device.type not in ("cpu", "cuda"):
        raise InputError(f"--device {name!r}: training runs on cpu or cuda (cuda:N)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"--device {name!r}: this PyTorch build or machine has no CUDA device")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise InputError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA "
                         "device(s), numbered from 0")


def _check_data(data: Path | None) -> None:
    if data is None:
        return
    if not data.is_dir():
        raise InputError(f"--data {data}: no such folder")
    if not ((data / "pcpnet_format").is_dir() or (data / "meshes").is_dir()):
        raise InputError(f"--data {data}: it holds neither pcpnet_format/ nor meshes/ (give the "
                         "folder that holds them, e.g. ../shared/data)")


def _describe_data(data_dir: str | None, description: dict) -> str:
    """One line on the real shapes a run trains and validates on (`description`: the
    training stream's)."""
    if not data_dir:
        return "data: synthetic shapes only (no --data)"
    real = ", ".join(description["real_shapes"])
    held = ", ".join(description["validation_shapes"]) or "none (synthetic shapes only)"
    return (f"data: synthetic shapes and, from {data_dir}, {real}; "
            f"real validation shapes: {held}")


def _run(args: argparse.Namespace, handler: _StopOnSignal | None = None) -> int:
    if getattr(args, "retain_freed_memory", False) and retain_freed_memory():
        print("freed memory is kept in the process for reuse (--no-retain-freed-memory: off)")
    run_dir = args.run_dir
    own = next((run_dir / name for name in ("checkpoint.pt", "weights.pt")
                if (run_dir / name).is_file()), None)
    if args.from_checkpoint is not None and own is not None:
        raise InputError(
            f"{run_dir} already holds a run ({own.name}); --from-checkpoint would replace it. "
            "Leave --from-checkpoint out to resume that run, or give a new --run-dir"
        )
    source = args.from_checkpoint or own
    _check_device(args.device)
    _check_data(args.data)
    extra = _json_fields(args.model_config, "--model-config")
    data_dir = str(args.data.resolve()) if args.data else None
    # (uniform, gradient, striped) shares, already checked by the parser; None keeps the run's
    density = getattr(args, "density_weights", None)
    if source is not None:
        state = load_checkpoint(source)
        model_fields = dict(state["model_config"])
        train_fields = dict(state["train_config"])
        given = {"patch_size": args.patch_size, "batch_size": args.batch_size, "seed": args.seed}
        if args.from_checkpoint is not None:  # a new run from those weights: options apply
            if args.patch_size is not None and extra.get("patch_size", args.patch_size) != \
                    args.patch_size:
                raise InputError(f"--patch-size {args.patch_size} and --model-config's "
                                 f"patch_size {extra['patch_size']} disagree")
            if args.patch_size is not None:
                model_fields["patch_size"] = args.patch_size
            train_fields.update({k: v for k, v in given.items()
                                 if k != "patch_size" and v is not None})
        else:  # resuming this folder's run: it keeps its own
            kept = {"patch_size": model_fields["patch_size"], **train_fields}
            for name, value in given.items():
                if value is not None and value != kept[name]:
                    how = ("--model-config '{\"patch_size\": N}' changes it (a new stage)"
                           if name == "patch_size" else "a new --run-dir with "
                           f"--from-checkpoint {own} can start from its weights with another")
                    raise InputError(f"--{name.replace('_', '-')} {value}: the run in {run_dir} "
                                     f"has {kept[name]}; {how}")
        model_fields.update(extra)  # e.g. adding the point head to a run; weights must fit
        model_config = _model_config(model_fields, "--model-config")
        train_config = TrainConfig.from_dict(train_fields)
        data_config = DataConfig.from_dict(state["data_config"])
        if args.from_checkpoint is not None:  # a new run: every shape of its data, as any new
            # run (the checkpoint's run may have named its own; older ones always did)
            data_config = dataclasses.replace(data_config, train_pcpnet=None, train_meshes=None)
        recorded = Path(data_config.data_dir) if data_config.data_dir else None
        if args.data is None and recorded is not None and not recorded.is_dir():
            raise InputError(f"{recorded}: the run's data folder (recorded in {source}) is not "
                             "there any more; give --data with its new place")
        overrides = {k: v for k, v in {
            "total_patches": args.total_patches,
            "decay_every_patches": args.decay_every_patches,
            "val_every_patches": args.val_every_patches,
            "bf16": getattr(args, "bf16", None),
            "ema_decay": getattr(args, "ema_decay", None),
            "point_loss_weight": getattr(args, "point_loss_weight", None),
            "point_loss_weighting": getattr(args, "point_loss_weighting", None),
        }.items() if v is not None}
        train_config = TrainConfig.from_dict({**train_config.to_dict(), **overrides,
                                              "threads": args.threads})
        data_overrides = {k: v for k, v in {
            "data_dir": data_dir, "density_weights": density}.items() if v is not None}
        data_config = dataclasses.replace(data_config, **data_overrides)
    else:
        fields = {"patch_size": args.patch_size or DEFAULT_PATCH_SIZE, **extra}
        model_config = _model_config({**ModelConfig().to_dict(), **fields}, "--model-config")
        total = args.total_patches or 28_800_000
        train_config = TrainConfig(
            batch_size=args.batch_size or DEFAULT_BATCH_SIZE,
            total_patches=total,
            decay_every_patches=args.decay_every_patches or max(1, total * 2 // 9),
            val_every_patches=args.val_every_patches or 20_000,
            seed=args.seed or 0,
            threads=args.threads,
            bf16=bool(getattr(args, "bf16", None)),
            ema_decay=getattr(args, "ema_decay", None) or 0.0,
            point_loss_weight=1.0 if args.point_loss_weight is None else args.point_loss_weight,
            point_loss_weighting=getattr(args, "point_loss_weighting", None) or "uniform",
        )
        data_config = DataConfig(data_dir=data_dir)
        if density is not None:
            data_config = dataclasses.replace(data_config, density_weights=density)
    trainer = Trainer(run_dir, model_config, train_config, data_config, device=args.device)
    if handler is not None:
        handler.trainer = trainer
    warning = slow_bf16_warning(train_config.bf16, trainer.device)
    if warning:
        print(warning, file=sys.stderr)
    if source is not None:
        # A new run from checkpoint.pt given --seed starts its random streams from that seed.
        trainer.load(source, restore_rng=not (args.from_checkpoint and args.seed is not None))
        print(f"resumed from {source} at step {trainer.step} "
              f"({trainer.patches_seen:,} patches seen)")
    print(_describe_data(data_config.data_dir, trainer.prepare_data()), flush=True)
    metrics = trainer.train(max_minutes=args.max_minutes, progress=not args.quiet)
    print(f"stopped at step {trainer.step} ({trainer.patches_seen:,} patches); "
          f"checkpoints in {run_dir}")
    if trainer.stop_requested:  # by a signal: saved, and the command ends as interrupted
        raise KeyboardInterrupt
    if metrics:
        print("last validation RMSE: " + ", ".join(
            f"{k} {v:.2f}" for k, v in metrics.items() if ":" not in k))
    return 0
