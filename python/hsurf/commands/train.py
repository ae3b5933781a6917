"""``hsurf train``: start or resume a training run (needs ``hsurf[train]``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._argtypes import int_at_least, positive_float, positive_int

NAME = "train"
HELP = "train (or resume) a model; needs hsurf[train]"


def _decay(text: str) -> float:
    """An --ema-decay value: a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return value


#: The largest seed PyTorch accepts (an unsigned 64-bit integer).
MAX_SEED = 2**64 - 1


def _seed(text: str) -> int:
    """A --seed value: an integer from 0 to :data:`MAX_SEED`."""
    value = int_at_least(text, 0, "an integer from 0 to 2**64 - 1")
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to 2**64 - 1, got {text!r}")
    return value


def _batch_size(text: str) -> int:
    """A --batch-size value: an integer >= 2 (BatchNorm needs two patches a step)."""
    return int_at_least(text, 2, "an integer >= 2 (BatchNorm needs two patches a step)")


def _non_negative(text: str) -> float:
    """A --point-loss-weight or --density-weights value: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value >= 0.0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


class _DensityWeights(argparse.Action):
    """--density-weights U G S: three numbers >= 0, not all zero."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        weights = tuple(values)  # type: ignore[call-overload]
        if not sum(weights) > 0:
            parser.error(f"{option_string}: at least one weight must be above 0")
        setattr(namespace, self.dest, weights)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run-dir", type=Path, required=True,
                        help="folder for checkpoints and log.jsonl; resumes if it has one")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder with pcpnet_format/ and/or meshes/ (e.g. ../shared/data): "
                        "a new run trains on every shape there but the validation shape "
                        "151A_100k_0 and its variants")
    parser.add_argument("--patch-size", type=positive_int, default=None,
                        help="patch size of a new run (default 700); resuming a run with another "
                        "is refused (--model-config '{\"patch_size\": N}' changes it)")
    parser.add_argument("--model-config", default=None,
                        help="JSON object of ModelConfig fields overriding the defaults, or "
                        "when resuming the checkpoint's (e.g. '{\"patch_size\": 512}': the "
                        "weights fit any patch size; the run records a new stage)")
    parser.add_argument("--batch-size", type=_batch_size, default=None,
                        help="patches per step of a new run (default 32, at least 2); resuming a "
                        "run with another is refused")
    parser.add_argument("--total-patches", type=positive_int, default=None)
    parser.add_argument("--decay-every-patches", type=positive_int, default=None)
    parser.add_argument("--val-every-patches", type=positive_int, default=None)
    parser.add_argument("--ema-decay", type=_decay, default=None,
                        help="keep an exponential moving average of the weights with this "
                        "per-step decay, e.g. 0.999 (about the last 1,000 steps); exports use "
                        "it; 0 turns it off; default: off for a new run, the run's setting "
                        "when resuming")
    parser.add_argument("--point-loss-weight", type=_non_negative, default=None,
                        help="weight of the point head's term in the loss (the term is this x "
                        "0.1 x its mean sine error; the seed head's is 0.1 x its own); "
                        "default: 1 for a new run, the run's setting when resuming")
    parser.add_argument("--point-loss-weighting", choices=("uniform", "merge"), default=None,
                        help="how the point head's term weighs a patch's points: alike "
                        "(uniform) or as fast mode's merge weighs their predictions, "
                        "exp(-2 (d/r)^2) with d a point's distance to the seed and r the "
                        "farthest's (merge); default: uniform for a new run, the run's setting "
                        "when resuming")
    parser.add_argument("--density-weights", type=_non_negative, nargs=3, default=None,
                        action=_DensityWeights,
                        metavar=("UNIFORM", "GRADIENT", "STRIPED"),
                        help="relative shares of the density variants among the training "
                        "clouds (striped ones give patches cut off on one side); default: "
                        "0.7 0.15 0.15 for a new run, the run's setting when resuming (a "
                        "change is recorded as a new stage)")
    parser.add_argument("--max-minutes", type=positive_float, default=None)
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                        help="bfloat16 autocast for the forward pass (loss, BatchNorm statistics "
                        "and weights stay float32); default: off for a new run, the run's "
                        "setting when resuming")
    parser.add_argument("--seed", type=_seed, default=None,
                        help="random seed of a new run (default 0); resuming a run with another "
                        "is refused; a run started --from-checkpoint draws from this seed if "
                        "given, else goes on with the checkpoint's random streams")
    parser.add_argument("--from-checkpoint", type=Path, default=None,
                        help="start from this checkpoint (weights.pt or checkpoint.pt)")
    parser.add_argument("--retain-freed-memory", action=argparse.BooleanOptionalAction,
                        default=True,
                        help="keep freed memory in the process for reuse (glibc's malloc on "
                        "Linux; no effect elsewhere): on virtual machines, where page faults "
                        "are slow, training steps run faster; the process keeps its peak "
                        "memory (default: on)")
    parser.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from ..errors import require

    require("torch", "train", "hsurf train")  # meshes need trimesh too: checked when read
    from ..training.cli import run_training

    return run_training(args)
