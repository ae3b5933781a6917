"""``hsurf export CHECKPOINT -o model.onnx``: a checkpoint to an hsurf ONNX model."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._argtypes import non_negative_int, positive_int

NAME = "export"
HELP = "export a training checkpoint to an hsurf ONNX model (parity-checked)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("-o", "--output", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=None,
                        help="folder with pcpnet_format/ or meshes/ whose first shape (151A_"
                        "100k_0005 or bunny100k if there) the parity check uses (default: a "
                        "generated shape)")
    parser.add_argument("--name", default=None, help="hsurf.model_name to record")
    from ..training.config import WEIGHT_CHOICES

    parser.add_argument("--weights", choices=WEIGHT_CHOICES, default="auto",
                        help="the run's weight average (if it kept one: auto) or the weights "
                        "of its last step")
    parser.add_argument("--patch-size", type=positive_int, default=None,
                        help="points per patch to run the weights at (default: the size they "
                             "trained at; the layers work per point, so any multiple of 4 of "
                             "at least 4 x kNN works)")
    parser.add_argument("--chunk", type=non_negative_int, default=1,
                        help="patches per step of the exported graph's loop (1, cache-friendly "
                             "on CPUs); 0 = one whole-batch graph (better on GPUs)")


def run(args: argparse.Namespace) -> int:
    from ..errors import require

    for module in ("torch", "onnx"):
        require(module, "train", "hsurf export")
    from ..training.export import export_checkpoint

    print(export_checkpoint(args.checkpoint, args.output, data_dir=args.data, name=args.name,
                            chunk=args.chunk, weights=args.weights,
                            patch_size=args.patch_size))
    return 0
