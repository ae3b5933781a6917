"""``hsurf info``: the ONNX Runtime in use and a model's metadata."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "info"
HELP = "show the runtime and a model's metadata"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=None)


def run(args: argparse.Namespace) -> int:
    from ..engine import (
        DEFAULT_FAST_COVERAGE,
        DEFAULT_FAST_SMOOTHING,
        DEFAULT_FAST_SMOOTHING_MIN,
        Engine,
        runtime_info,
    )

    info = runtime_info()
    print(f"ONNX Runtime {info['version']}; providers: {', '.join(info['providers'])}")
    engine = Engine(model=args.model, threads=1)
    print(f"model: {engine.model_path or '(bytes)'}")
    if engine.has_fast_mode:
        print(f"  default mode: fast (point head, fast_coverage {DEFAULT_FAST_COVERAGE}, "
              f"fast_smoothing {DEFAULT_FAST_SMOOTHING}, fast_smoothing_min "
              f"{DEFAULT_FAST_SMOOTHING_MIN}); `hsurf normals` and `hsurf eval` take "
              "--mode per-point for the per-point mode")
    else:
        print("  default mode: per-point (the model has no point head)")
    for key, value in sorted(engine.metadata.items()):
        print(f"  {key} = {value if len(value) < 200 else value[:200] + '...'}")
    return 0
