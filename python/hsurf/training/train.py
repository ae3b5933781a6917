"""The training loop: Adam with step decay, validation per noise level, resumable checkpoints.

Schedule. The paper trains 900 epochs of 1000 patches for each of 32 shapes (8 shapes x 4 noise
levels: 32,000 patches an epoch), lr 5e-4 multiplied by 0.2 every 200 epochs. Here an "epoch"
is not a pass over a fixed set (the data is generated), so the schedule is stated in patches:
``lr = 5e-4 * 0.2 ** (patches_seen // decay_every_patches)`` with ``decay_every_patches`` =
200 * 32,000 = 6.4M by default (the published schedule); a shorter run sets it to the same
fraction (2/9) of its total budget.

Checkpoints (``torch.save`` dicts, format ``hsurf-checkpoint-1``):
- ``checkpoint.pt``: model, optimizer, step, patches seen, RNG states, configs, history and
  stages (each model configuration and schedule the run has had, with where it began) and
  the seconds of optimisation steps on each machine;
- ``weights.pt``: the same without optimizer and RNG, weights in float16 (small, committable).
Either resumes training; from ``weights.pt`` the optimizer starts afresh.

Weight average. With ``ema_decay`` = d > 0 the run also keeps an exponential moving average of
the weights (and BatchNorm statistics): after each step ``avg = d * avg + (1 - d) * weights``,
started from the weights where averaging began. It averages over about 1 / (1 - d) recent
steps, so the exported model depends less on where training stopped (at a small learning rate
the validation error of consecutive checkpoints swings by several tenths of a degree). Both
checkpoints hold it as ``model_average``; validation scores it too (``average:`` keys), and
:func:`model_from_checkpoint` exports it when present.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pickle
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import HsurfError, InputError, PointCloudFileError, first_line
from ..io.atomic import atomic_output, remove_stale_temporaries
from .config import WEIGHT_CHOICES, ModelConfig
from .dataset import (
    DataConfig,
    TrainingStream,
    ValidationSet,
    build_validation_set,
    check_validation_shapes,
)
from .loss import hsurf_loss
from .model import HSurfNet

CHECKPOINT_FORMAT = "hsurf-checkpoint-1"
#: choices of TrainConfig.point_loss_weighting
POINT_LOSS_WEIGHTINGS = ("uniform", "merge")


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32
    lr: float = 5e-4
    lr_decay: float = 0.2
    decay_every_patches: int = 6_400_000
    total_patches: int = 28_800_000  #: 900 paper epochs
    val_every_patches: int = 20_000
    log_every_steps: int = 10
    checkpoint_every_minutes: float = 10.0
    seed: int = 0
    threads: int = 2
    bf16: bool = False  #: bfloat16 autocast of the forward pass (CPU or CUDA)
    point_loss_weight: float = 1.0  #: weight of the point head's 0.1 * sin loss (if any)
    #: how the point head's loss weighs a patch's M points: "uniform" (alike) or "merge"
    #: (as fast mode's merge weighs their predictions, see :func:`merge_weights`)
    point_loss_weighting: str = "uniform"
    ema_decay: float = 0.0  #: per-step decay of the weight average (0: none; see above)

    def __post_init__(self) -> None:
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be at least 2 (BatchNorm needs two patches a "
                             f"step), got {self.batch_size!r}")
        if not (self.point_loss_weight >= 0.0 and math.isfinite(self.point_loss_weight)):
            raise ValueError(f"point_loss_weight must be a finite number >= 0, "
                             f"got {self.point_loss_weight!r}")
        if self.point_loss_weighting not in POINT_LOSS_WEIGHTINGS:
            raise ValueError(f"point_loss_weighting must be one of "
                             f"{', '.join(POINT_LOSS_WEIGHTINGS)}, "
                             f"got {self.point_loss_weighting!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def point_sin_loss(pred: torch.Tensor, truth: torch.Tensor,
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |n_hat x n| over (B, M, 3) unit predictions and ground truths (unoriented); with
    (B, M) `weights`, their weighted mean."""
    truth = torch.nn.functional.normalize(truth, dim=-1)
    sin = torch.linalg.vector_norm(torch.cross(pred, truth, dim=-1), dim=-1)
    if weights is None:
        return sin.mean()
    return (weights * sin).sum() / weights.sum()


def merge_weights_torch(points: torch.Tensor) -> torch.Tensor:
    """:func:`merge_weights` of (B, M, 3) patch points (sorted by distance to the seed) as a
    (B, M) tensor: exp(-2 (d / r)^2)."""
    d = torch.linalg.vector_norm(points, dim=-1)
    r = d[:, -1:]  # the largest distance: where it is 0, so is every d, and t = 0
    t = d / torch.where(r > 0, r, torch.ones_like(r))
    return torch.exp(-2.0 * t.square())


def training_loss(outputs: tuple[torch.Tensor, ...], patches: torch.Tensor,
                  normals: torch.Tensor, point_normals: torch.Tensor | None = None,
                  point_loss_weight: float = 1.0,
                  point_loss_weighting: str = "uniform") -> tuple[torch.Tensor, dict]:
    """The loss a training step minimises: :func:`hsurf_loss` of the seed normal and weights,
    plus ``point_loss_weight * 0.1 *`` :func:`point_sin_loss` of the point head's (B, M, 3)
    output against ``point_normals`` when the model has one, its M points weighed alike
    (``"uniform"``) or as fast mode merges them (``"merge"``). Returns (loss, parts)."""
    loss, parts = hsurf_loss(outputs[0].float(), outputs[1].float(), patches, normals)
    if len(outputs) > 2 and point_normals is not None:
        weights = None
        if point_loss_weighting == "merge":
            weights = merge_weights_torch(patches[:, :point_normals.shape[1]].float())
        point_sin = point_sin_loss(outputs[2].float(), point_normals, weights)
        loss = loss + point_loss_weight * 0.1 * point_sin
        parts = {**parts, "point_sin": point_sin.detach()}
    return loss, parts


def seed_point_targets(outputs: tuple[torch.Tensor, ...],
                       normals: torch.Tensor) -> torch.Tensor | None:
    """Targets for the point head when only each patch's seed normal is known: the (B, 3)
    `normals` repeated over the head's M points as a (B, M, 3) view, or None when the model
    has no point head. Benchmarks use it to time a full step without per-point truths."""
    if len(outputs) <= 2:
        return None
    return normals.unsqueeze(1).expand(-1, outputs[2].shape[1], -1)


def _schedule(config: TrainConfig) -> dict:
    """The fields of `config` that decide what is trained (all but threads and bookkeeping)."""
    skip = {"threads", "val_every_patches", "log_every_steps", "checkpoint_every_minutes"}
    return {k: v for k, v in config.to_dict().items() if k not in skip}


def learning_rate(config: TrainConfig, patches_seen: int) -> float:
    return config.lr * config.lr_decay ** (patches_seen // config.decay_every_patches)


def cpu_model_name() -> str:
    """The CPU's model name from /proc/cpuinfo, else the architecture (e.g. "x86_64")."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def hardware_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA)"
    return f"{cpu_model_name()}, {torch.get_num_threads()} threads"


#: The largest magnitude float16 holds; a tensor beyond it stays float32 in weights.pt.
FLOAT16_MAX = 65504.0


def _stored(tensor: torch.Tensor, weights_only: bool) -> torch.Tensor:
    """`tensor` as a checkpoint stores it: on the CPU, and in weights.pt (`weights_only`) as
    float16 where every value fits (a larger one would become infinite)."""
    if (weights_only and tensor.is_floating_point() and tensor.numel()
            and float(tensor.detach().abs().max()) <= FLOAT16_MAX):
        tensor = tensor.half()
    return tensor.cpu()


class TrainingError(HsurfError, RuntimeError):
    """Training cannot go on (the loss diverged, a checkpoint cannot be saved); the
    checkpoints saved before are kept."""


def _key_summary(keys: list[str], shown: int = 3) -> str:
    """`keys` as "N (a, b, c, ...)", or "none"."""
    if not keys:
        return "none"
    return f"{len(keys)} ({', '.join(keys[:shown])}{', ...' if len(keys) > shown else ''})"


class ValidationStoppedError(Exception):
    """:func:`evaluate` was told to stop between two batches."""


@torch.no_grad()
def evaluate(model: HSurfNet, validation: ValidationSet, device: torch.device,
             batch_size: int = 64,
             should_stop: Callable[[], bool] | None = None) -> dict[str, float]:
    """Unoriented angle RMSE (degrees) per variant, and of the patch's PCA axis for reference;
    with point normals in `validation`, also of the point head over each patch's M nearest
    points (``points:`` keys, every point counting alike) and the same errors weighted as fast
    mode's merge weighs each prediction (``points_merged:`` keys: weight exp(-2 (d/r)^2), d the
    point's distance to the seed, r the M-th point's). One forward pass per batch serves all.
    Raises ValidationStoppedError when `should_stop()` is true before a batch."""
    was_training = model.training
    model.eval()
    out: dict[str, float] = {}
    points: dict[str, float] = {}
    try:
        for name, (patches, normals) in validation.variants.items():
            preds, point_preds = [], []
            for start in range(0, len(patches), batch_size):
                if should_stop is not None and should_stop():
                    raise ValidationStoppedError
                chunk = torch.from_numpy(patches[start:start + batch_size]).to(device)
                outputs = model(chunk)
                preds.append(outputs[0].float().cpu().numpy())
                if validation.point_normals:
                    point_preds.append(outputs[2].float().cpu().numpy())
            out[name] = _rmse_degrees(np.concatenate(preds), normals)
            pca = np.degrees(np.arccos(np.clip(np.abs(normals[:, 2]), 0, 1)))
            out[f"pca_patch:{name}"] = float(np.sqrt(np.mean(pca**2)))
            if validation.point_normals:
                truth = validation.point_normals[name]
                errors = _angles_degrees(np.concatenate(point_preds), truth)
                points[f"points:{name}"] = float(np.sqrt(np.mean(errors**2)))
                weights = merge_weights(patches[:, :truth.shape[1]])
                points[f"points_merged:{name}"] = float(np.sqrt(np.sum(weights * errors**2)
                                                                / np.sum(weights)))
    finally:
        model.train(was_training)
    out["average"] = float(np.mean([out[name] for name in validation.variants]))
    out.update(points)
    return out


def merge_weights(points: np.ndarray) -> np.ndarray:
    """(B, M) fast mode's merge weights of (B, M, 3) patch points sorted by distance to the seed.

    exp(-2 (d / r)^2), d = a point's distance to the seed (the origin), r = the last point's,
    as ``cpp/src/engine.cpp`` weighs each point-head prediction (reach = M); computed by
    :func:`merge_weights_torch`, which the merge-weighted training loss uses.
    """
    return merge_weights_torch(torch.from_numpy(np.ascontiguousarray(points))).numpy()


def _angles_degrees(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Unoriented angles (degrees) between (..., 3) predictions and ground truths."""
    cos = np.abs(np.sum(pred * truth, axis=-1)) / (
        np.linalg.norm(pred, axis=-1) * np.linalg.norm(truth, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def _rmse_degrees(pred: np.ndarray, truth: np.ndarray) -> float:
    """Unoriented angle RMSE (degrees) between (..., 3) predictions and ground truths."""
    return float(np.sqrt(np.mean(_angles_degrees(pred, truth) ** 2)))


class Trainer:
    """Owns the model, optimizer, data and bookkeeping of one run folder."""

    def __init__(self, run_dir: Path, model_config: ModelConfig, train_config: TrainConfig,
                 data_config: DataConfig, device: str = "cpu") -> None:
        self.run_dir = Path(run_dir)  # made when training writes its first file
        self.model_config = model_config
        self.train_config = train_config
        self.data_config = data_config
        self.device = torch.device(device)
        if self.device.type == "cpu":
            torch.set_num_threads(train_config.threads)
        torch.manual_seed(train_config.seed)
        self.rng = np.random.default_rng(train_config.seed)
        self.model = HSurfNet(model_config).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=train_config.lr)
        self.step = 0
        self.patches_seen = 0
        self.wall_seconds = 0.0
        #: seconds of optimisation steps per machine (:func:`hardware_description`); a run
        #: resumed from a checkpoint older than this record has less here than wall_seconds.
        self.hardware_seconds: dict[str, float] = {}
        self.history: list[dict] = []
        #: the run's model configurations in order, each with the step and patch count at
        #: which it began (a run resumed with another patch size or head adds a stage).
        self.stages: list[dict] = [self._stage()]
        self.resumed_from: str | None = None
        self._stop_requested = False
        self._save_on_exit = True
        self._saved_step: int | None = None  #: the step of the last checkpoint written
        #: the weight average (state_dict keys, float32) and the step at which it began
        self.average: dict[str, torch.Tensor] | None = None
        self.average_since_step: int | None = None
        self._average_model: HSurfNet | None = None
        self._stream: TrainingStream | None = None
        self._validation: ValidationSet | None = None

    # ----------------------------------------------------------------- checkpoints
    def state(self, weights_only: bool) -> dict:
        model_state = {k: _stored(v, weights_only) for k, v in self.model.state_dict().items()}
        state = {
            "format": CHECKPOINT_FORMAT,
            "model_config": self.model_config.to_dict(),
            "train_config": self.train_config.to_dict(),
            "data_config": self.data_config.to_dict(),
            "data_description": self._stream.describe() if self._stream else None,
            "model": model_state,
            "step": self.step,
            "patches_seen": self.patches_seen,
            "wall_seconds": self.wall_seconds,
            "hardware": hardware_description(self.device),
            "hardware_seconds": dict(self.hardware_seconds),
            "history": self.history,
            "stages": self.stages,
            "weights_only": weights_only,
        }
        if self.average is not None:
            state["model_average"] = {k: _stored(v, weights_only)
                                      for k, v in self.average.items()}
            state["average"] = {"ema_decay": self.train_config.ema_decay,
                                "since_step": self.average_since_step}
        if not weights_only:
            state["optimizer"] = self.optimizer.state_dict()
            state["rng"] = {"numpy": self.rng.bit_generator.state,
                            "torch": torch.get_rng_state()}
        return state

    def finite_weights(self) -> bool:
        """Whether every weight (and the weight average's) is finite."""
        tensors = list(self.model.state_dict().values()) + list((self.average or {}).values())
        return all(bool(torch.isfinite(t).all()) for t in tensors if t.is_floating_point())

    def save(self) -> None:
        """Writes checkpoint.pt and weights.pt, each replacing its predecessor only once it is
        complete. TrainingError (the predecessors kept) for non-finite weights or a failed
        write (a full disk, ...)."""
        if not self.finite_weights():
            raise TrainingError(f"the weights are not finite at step {self.step}: not saved, "
                                f"{self._kept()}")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for weights_only, name in ((False, "checkpoint.pt"), (True, "weights.pt")):
            if self._saved_step is None:  # what a killed save of this run's left behind
                remove_stale_temporaries(self.run_dir, name)
            buffer = io.BytesIO()  # so that a full disk is an OSError with its reason
            torch.save(self.state(weights_only), buffer)
            try:
                with atomic_output(self.run_dir / name) as tmp:
                    tmp.write_bytes(buffer.getbuffer())
            except PointCloudFileError as exc:
                raise TrainingError(f"saving the checkpoint failed: {exc} (the previous "
                                    f"{name}, if any, is kept)") from None
        self._saved_step = self.step

    def _kept(self) -> str:
        """What stays of the run when it leaves without saving."""
        if (self.run_dir / "checkpoint.pt").is_file():
            return f"the last checkpoint in {self.run_dir} is kept"
        return f"{self.run_dir} holds no checkpoint yet"

    def skip_saving_on_exit(self) -> None:
        """Makes :meth:`train` leave without saving (a second Ctrl-C: stop at once)."""
        self._save_on_exit = False

    def load(self, path: Path, restore_rng: bool = True) -> None:
        """Resumes from a checkpoint; a model with a point head may start from one without
        (the head's parameters then keep their initial values). With `restore_rng` False the
        random streams stay those of this trainer's seed (a new run given its own seed)."""
        state = load_checkpoint(path)
        weights = {k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()}
        shapes = self.model.state_dict()
        wrong = [f"{k} {tuple(v.shape)} (the model's: {tuple(shapes[k].shape)})"
                 for k, v in weights.items() if k in shapes and v.shape != shapes[k].shape]
        if wrong:
            raise InputError(f"{path}: its weights do not fit this model configuration: "
                             + ", ".join(wrong[:3]) + (" ..." if len(wrong) > 3 else ""))
        if not all(bool(torch.isfinite(v).all()) for v in weights.values()
                   if v.is_floating_point()):
            raise InputError(f"{path}: its weights are not all finite (a diverged run?)")
        missing, unexpected = self.model.load_state_dict(weights, strict=False)
        if unexpected or any(not k.startswith("point_") for k in missing):
            raise InputError(f"{path} does not match the model: missing weights "
                             f"{_key_summary(missing)}, unexpected weights "
                             f"{_key_summary(unexpected)}")
        if missing:  # a new head: the optimizer state of the old parameter list does not fit
            state = {k: v for k, v in state.items() if k != "optimizer"}
        self.step = int(state["step"])
        self.patches_seen = int(state["patches_seen"])
        self.wall_seconds = float(state.get("wall_seconds", 0.0))
        self.hardware_seconds = {k: float(v)
                                 for k, v in (state.get("hardware_seconds") or {}).items()}
        self.history = list(state.get("history", []))
        self.stages = checkpoint_stages(state)
        last = self.stages[-1]
        # (A stage recorded before a field existed holds the field's default; one recorded
        # before stages held the data mix trained on the checkpoint's.)
        before = _schedule(TrainConfig.from_dict(last["schedule"]))
        mix_before = list(last.get("density_weights") or DataConfig.from_dict(
            state.get("data_config") or {}).density_weights)
        if (last["model_config"], before, mix_before) != (
                self.model_config.to_dict(), _schedule(self.train_config),
                list(self.data_config.density_weights)):
            self.stages.append(self._stage())
        # The average restarts when the model changes (a new head or patch size).
        same_model = state["model_config"] == self.model_config.to_dict() and not missing
        if "model_average" in state and self.train_config.ema_decay > 0 and same_model:
            self.average = {k: v.float().to(self.device) if v.is_floating_point()
                            else v.to(self.device) for k, v in state["model_average"].items()}
            self.average_since_step = int(state["average"]["since_step"])
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        if "rng" in state and restore_rng:
            self.rng.bit_generator.state = state["rng"]["numpy"]
            torch.set_rng_state(state["rng"]["torch"])
        self.resumed_from = str(path)

    def _stage(self) -> dict:
        return {"from_step": self.step, "from_patches": self.patches_seen,
                "model_config": self.model_config.to_dict(),
                "schedule": _schedule(self.train_config),
                "density_weights": list(self.data_config.density_weights)}

    # ----------------------------------------------------------------- training
    @torch.no_grad()
    def update_average(self) -> None:
        """One step of the weight average (a no-op when ``ema_decay`` is 0)."""
        decay = self.train_config.ema_decay
        if not decay > 0:
            return
        current = self.model.state_dict()
        if self.average is None:
            self.average = {k: v.detach().clone().float() if v.is_floating_point()
                            else v.detach().clone() for k, v in current.items()}
            self.average_since_step = self.step
            return
        for key, value in current.items():
            if value.is_floating_point():
                self.average[key].lerp_(value.float(), 1.0 - decay)
            else:
                self.average[key].copy_(value)

    def log(self, record: dict) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / "log.jsonl", "a") as handle:
            handle.write(json.dumps(record) + "\n")

    def validate(self) -> dict[str, float]:
        """Scores the validation split (and the weight average), logs and returns the record's
        metrics; {} when :meth:`request_stop` came in the middle (nothing is logged then)."""
        if self._validation is None:
            self._validation = build_validation_set(
                self.data_config, self.model_config.patch_size,
                point_normals=self.model_config.num_out if self.model_config.point_head else 0)

        def stop() -> bool:
            return self._stop_requested

        try:
            metrics = evaluate(self.model, self._validation, self.device, should_stop=stop)
            if self.average is not None:
                if self._average_model is None:
                    self._average_model = HSurfNet(self.model_config).to(self.device)
                self._average_model.load_state_dict(self.average)
                scores = evaluate(self._average_model, self._validation, self.device,
                                  should_stop=stop)
                metrics.update({f"average:{k}": v for k, v in scores.items()
                                if not k.startswith("pca_patch:")})
        except ValidationStoppedError:  # a stop request (Ctrl-C): no record; the run saves
            return {}
        record = {"kind": "validation", "step": self.step, "patches_seen": self.patches_seen,
                  "patch_size": self.model_config.patch_size,
                  "wall_seconds": round(self.wall_seconds, 1), **metrics}
        self.history.append(record)
        self.log(record)
        return metrics

    def request_stop(self) -> None:
        """Makes :meth:`train` stop after the step in progress, or drop a validation in
        progress (safe from a signal handler)."""
        self._stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def prepare_data(self) -> dict:
        """Reads the training shapes and checks the validation split's real shapes (an error
        naming the file for a broken one); returns the stream's :meth:`describe`."""
        if self._stream is None:
            check_validation_shapes(self.data_config, self.model_config.patch_size)
            self._stream = TrainingStream(
                self.data_config, self.model_config.patch_size, self.rng,
                threads=self.train_config.threads,
                point_normals=self.model_config.num_out if self.model_config.point_head else 0)
        return self._stream.describe()

    def train(self, max_minutes: float | None = None, progress: bool = True) -> dict:
        """Trains until `total_patches`, `max_minutes` or :meth:`request_stop`; returns the last
        validation metrics. All data is read first (:meth:`prepare_data`). Saves the
        checkpoints on the way out, except after :meth:`skip_saving_on_exit`, a diverged loss
        (TrainingError), an exception in the middle of an optimisation step (the parameters
        would be half updated) or another exception before any step since the last save: the
        last checkpoint saved is kept then."""
        cfg = self.train_config
        data = self.prepare_data()
        bar = None
        if progress:
            from tqdm import tqdm

            interactive = sys.stderr.isatty()
            bar = tqdm(total=cfg.total_patches, initial=self.patches_seen, unit="patch",
                       unit_scale=True, dynamic_ncols=True, smoothing=0.05,
                       mininterval=0.5 if interactive else 60.0)
        deadline = None if max_minutes is None else time.monotonic() + 60 * max_minutes
        last_save = time.monotonic()
        next_val = (self.patches_seen // cfg.val_every_patches + 1) * cfg.val_every_patches
        metrics: dict = {}
        self.model.train()
        running = []
        hardware = hardware_description(self.device)
        self.log({"kind": "session", "step": self.step, "patches_seen": self.patches_seen,
                  "hardware": hardware, "bf16": cfg.bf16, "resumed_from": self.resumed_from,
                  "wall_seconds": round(self.wall_seconds, 1),
                  "real_shapes": data["real_shapes"],
                  "validation_shapes": data["validation_shapes"]})
        updating = False
        first_step = self.step
        failure: BaseException | None = None
        try:
            while self.patches_seen < cfg.total_patches and not self._stop_requested:
                if deadline is not None and time.monotonic() >= deadline:
                    break
                t0 = time.monotonic()
                batch = self._stream.next_batch(cfg.batch_size)
                patches = batch[0]
                x = torch.from_numpy(patches).to(self.device)
                n = torch.from_numpy(batch[1]).to(self.device)
                for group in self.optimizer.param_groups:
                    group["lr"] = learning_rate(cfg, self.patches_seen)
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                    outputs = self.model(x)
                point_normals = (torch.from_numpy(batch[2]).to(self.device)
                                 if len(outputs) > 2 else None)
                loss, parts = training_loss(outputs, x, n, point_normals, cfg.point_loss_weight,
                                            cfg.point_loss_weighting)
                loss_value = float(loss.detach())
                if not math.isfinite(loss_value):
                    raise TrainingError(
                        f"the loss became {loss_value} at step {self.step + 1}: training "
                        f"diverged; not saved, {self._kept()}")
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                updating = True  # from here to the patch count, the state is in between
                self.optimizer.step()
                self.step += 1
                self.update_average()
                self.patches_seen += len(patches)
                updating = False
                elapsed = time.monotonic() - t0
                self.wall_seconds += elapsed
                self.hardware_seconds[hardware] = self.hardware_seconds.get(hardware, 0.0) + elapsed
                running.append(loss_value)
                if bar is not None:
                    bar.update(len(patches))
                    bar.set_postfix(loss=f"{np.mean(running[-50:]):.4f}",
                                    lr=f"{learning_rate(cfg, self.patches_seen):.1e}",
                                    refresh=False)
                if self.step % cfg.log_every_steps == 0:
                    self.log({"kind": "train", "step": self.step,
                              "patches_seen": self.patches_seen,
                              "loss": float(np.mean(running[-cfg.log_every_steps:])),
                              **{k: float(v) for k, v in parts.items()},
                              "lr": learning_rate(cfg, self.patches_seen),
                              "wall_seconds": round(self.wall_seconds, 1)})
                if self.patches_seen >= next_val:
                    scores = self.validate()
                    if not scores:  # stopped in the middle
                        break
                    metrics = scores
                    next_val += cfg.val_every_patches
                    if bar is not None:
                        bar.write(f"step {self.step}: validation RMSE " + ", ".join(
                            f"{k} {v:.2f}" for k, v in metrics.items() if ":" not in k))
                if time.monotonic() - last_save > 60 * cfg.checkpoint_every_minutes:
                    self.save()
                    last_save = time.monotonic()
        except BaseException as exc:
            failure = exc
            raise
        finally:
            if bar is not None:
                bar.close()
            if updating:
                print(f"interrupted inside optimisation step {self.step}: not saved, "
                      f"{self._kept()}", file=sys.stderr)
            elif not self._save_on_exit:
                print(f"stopped at once at step {self.step}: not saved, {self._kept()}",
                      file=sys.stderr)
            elif failure is None or not (isinstance(failure, TrainingError)
                                         or self.step in (first_step, self._saved_step)):
                self.save()
        return metrics


def checkpoint_stages(state: dict) -> list[dict]:
    """The stages of the run that wrote checkpoint dict `state` (see ``Trainer.stages``).

    A checkpoint written before stages were recorded has one, from the start, with the
    configuration it holds (earlier changes, if any, were not recorded).
    """
    return list(state.get("stages") or [
        {"from_step": 0, "from_patches": 0, "model_config": state["model_config"],
         "schedule": _schedule(TrainConfig.from_dict(state["train_config"]))}])


def last_validation_at(state: dict, patch_size: int) -> dict | None:
    """The last validation record in checkpoint dict `state` made while the run trained at
    `patch_size`, or None. Records written before they carried ``patch_size`` belong to the
    stage that had begun before their patch count."""
    stages = checkpoint_stages(state)
    found = None
    for record in state.get("history") or []:
        size = record.get("patch_size")
        if size is None:
            stage = next((st for st in reversed(stages)
                          if st["from_patches"] < record["patches_seen"]), stages[0])
            size = stage["model_config"]["patch_size"]
        if size == patch_size:
            found = record
    return found


def load_checkpoint(path: str | os.PathLike[str]) -> dict:
    """Loads a checkpoint dict and checks its format (InputError if it is not one).

    Only tensors and plain data are unpickled (``weights_only``): a file that holds other
    Python objects, which could run code as they load, is refused.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except pickle.UnpicklingError as exc:
        first = first_line(exc)
        if "weights only load failed" in first.lower():
            raise InputError(f"{path} holds Python objects other than tensors and plain data, "
                             "which could run code as they load: not an hsurf training "
                             "checkpoint, not loaded") from None
        raise InputError(f"{path} is not an hsurf training checkpoint (torch.load: "
                         f"{first})") from None
    except (OSError, EOFError, RuntimeError, ValueError) as exc:
        first = first_line(exc)
        raise InputError(f"{path} is not an hsurf training checkpoint (torch.load: "
                         f"{type(exc).__name__}: {first})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path} is not an hsurf training checkpoint ({CHECKPOINT_FORMAT})")
    return state


def model_from_checkpoint(path: str | os.PathLike[str],
                          weights: str = "auto") -> tuple[HSurfNet, dict]:
    """The trained model (float32, eval mode) and the checkpoint dict.

    `weights`: ``"latest"`` (the weights of the last step), ``"average"`` (the run's weight
    average; ValueError if it kept none) or ``"auto"`` (the average if there is one). The
    returned dict's ``"exported_weights"`` says which was used.
    """
    if weights not in WEIGHT_CHOICES:
        raise ValueError(f"weights must be one of {', '.join(WEIGHT_CHOICES)}, not {weights!r}")
    state = load_checkpoint(path)
    has_average = "model_average" in state
    if weights == "average" and not has_average:
        raise InputError(f"{path} has no weight average (the run trained with ema_decay 0)")
    use_average = has_average and weights != "latest"
    key = "model_average" if use_average else "model"
    try:
        model = HSurfNet(ModelConfig.from_dict(state["model_config"]))
        source = state[key]
        model.load_state_dict({k: v.float() if v.is_floating_point() else v
                               for k, v in source.items()})
    except KeyError as exc:
        raise InputError(f"{path}: a damaged hsurf checkpoint: it has no {exc}") from None
    except (RuntimeError, TypeError, ValueError, AttributeError) as exc:
        first = first_line(exc)
        raise InputError(f"{path}: a damaged hsurf checkpoint: its {key!r} weights do not fit "
                         f"its model configuration ({first})") from None
    model.eval()
    state["exported_weights"] = "average" if use_average else "latest"
    return model, state
