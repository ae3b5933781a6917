"""``hsurf train``: start or resume a training run in a run folder."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys

from .config import ModelConfig
from .dataset import DataConfig
from .memory import retain_freed_memory
from .precision import slow_bf16_warning
from .train import TrainConfig, Trainer, load_checkpoint


def _stop_on_signal(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run_training(args: argparse.Namespace) -> int:
    # A background job (`nohup ... &`) starts with SIGINT ignored: restore Ctrl-C, and let
    # SIGTERM stop the run the same way, so either one saves the checkpoints before exiting.
    # The caller's handlers come back afterwards (hsurf.cli.main may run inside a program).
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _stop_on_signal)
    try:
        return _run(args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "retain_freed_memory", False) and retain_freed_memory():
        print("freed memory is kept in the process for reuse (--no-retain-freed-memory: off)")
    run_dir = args.run_dir
    source = args.from_checkpoint
    for name in ("checkpoint.pt", "weights.pt"):
        if source is None and (run_dir / name).is_file():
            source = run_dir / name
    data_dir = str(args.data.resolve()) if args.data else None
    # (uniform, gradient, striped) shares, already checked by the parser; None keeps the run's
    density = getattr(args, "density_weights", None)
    if source is not None:
        state = load_checkpoint(source)
        model_fields = dict(state["model_config"])
        if args.model_config:  # e.g. adding the point head to a run; weights must still fit
            model_fields.update(json.loads(args.model_config))
        model_config = ModelConfig.from_dict(model_fields)
        train_config = TrainConfig.from_dict(state["train_config"])
        data_config = DataConfig.from_dict(state["data_config"])
        overrides = {k: v for k, v in {
            "total_patches": args.total_patches,
            "decay_every_patches": args.decay_every_patches,
            "val_every_patches": args.val_every_patches,
            "bf16": getattr(args, "bf16", None),
            "ema_decay": getattr(args, "ema_decay", None),
            "point_loss_weight": getattr(args, "point_loss_weight", None),
        }.items() if v is not None}
        train_config = TrainConfig.from_dict({**train_config.to_dict(), **overrides,
                                              "threads": args.threads})
        data_overrides = {k: v for k, v in {
            "data_dir": data_dir, "density_weights": density}.items() if v is not None}
        data_config = dataclasses.replace(data_config, **data_overrides)
    else:
        fields = {"patch_size": args.patch_size}
        if args.model_config:
            fields.update(json.loads(args.model_config))
        model_config = ModelConfig.from_dict({**ModelConfig().to_dict(), **fields})
        total = args.total_patches or 28_800_000
        train_config = TrainConfig(
            batch_size=args.batch_size,
            total_patches=total,
            decay_every_patches=args.decay_every_patches or max(1, total * 2 // 9),
            val_every_patches=args.val_every_patches or 20_000,
            seed=args.seed,
            threads=args.threads,
            bf16=bool(getattr(args, "bf16", None)),
            ema_decay=getattr(args, "ema_decay", None) or 0.0,
            point_loss_weight=1.0 if args.point_loss_weight is None else args.point_loss_weight,
        )
        data_config = DataConfig(data_dir=data_dir)
        if density is not None:
            data_config = dataclasses.replace(data_config, density_weights=density)
    trainer = Trainer(run_dir, model_config, train_config, data_config, device=args.device)
    warning = slow_bf16_warning(train_config.bf16, trainer.device)
    if warning:
        print(warning, file=sys.stderr)
    if source is not None:
        trainer.load(source)
        print(f"resumed from {source} at step {trainer.step} "
              f"({trainer.patches_seen:,} patches seen)")
    metrics = trainer.train(max_minutes=args.max_minutes, progress=not args.quiet)
    print(f"stopped at step {trainer.step} ({trainer.patches_seen:,} patches); "
          f"checkpoints in {run_dir}")
    if metrics:
        print("last validation RMSE: " + ", ".join(
            f"{k} {v:.2f}" for k, v in metrics.items() if ":" not in k))
    return 0
