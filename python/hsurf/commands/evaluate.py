"""``hsurf eval FOLDER --lists ...``: PCPNet-protocol accuracy of a model beside PCA."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from ._argtypes import non_negative_int, positive_int, unit_share
from ._mode import resolve_mode

NAME = "eval"
HELP = "evaluate a model against PCA on a PCPNet-format folder and list files"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..engine import DEFAULT_FAST_SMOOTHING, DEFAULT_FAST_SMOOTHING_MIN, MODES

    parser.add_argument("folder", type=Path, help="PCPNet-format folder (.xyz, .normals, .pidx)")
    parser.add_argument("--lists", nargs="+", required=True, metavar="LIST",
                        help="list files, one column each (also looked up in FOLDER and "
                             "FOLDER/list, '.txt' optional)")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    parser.add_argument("--threads", type=positive_int, default=None)
    parser.add_argument("--mode", choices=MODES, default="auto",
                        help="engine mode on the query points (default auto: fast when the "
                             "model has a point head; see hsurf normals --mode)")
    parser.add_argument("--fast-smoothing", type=non_negative_int, default=DEFAULT_FAST_SMOOTHING,
                        metavar="K", help="fast mode's smoothing neighbours (see hsurf normals; "
                                          "0: none)")
    parser.add_argument("--fast-smoothing-min", type=non_negative_int,
                        default=DEFAULT_FAST_SMOOTHING_MIN, metavar="K",
                        help="fast mode's adaptive smoothing: smallest K (see hsurf normals; "
                             f"default {DEFAULT_FAST_SMOOTHING_MIN}; 0: a fixed K)")
    parser.add_argument("--fast-seed-share", type=unit_share, default=0.0, metavar="S",
                        help="in fast mode, blend each query's seed-head normal (one patch "
                             "per query, per-point mode's) into fast mode's with this share "
                             "(default 0: fast mode alone; 0.25 was best on the tuning split)")
    parser.add_argument("--pca-k", nargs="+", type=positive_int, default=[32, 64, 128], metavar="K",
                        help="PCA neighbourhood sizes shown beside the model (default: 32 64 128)")
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    parser.add_argument("--plot", type=Path, default=None,
                        help="write the PGP curve (0-90 degrees, one per method) as a PNG")
    parser.add_argument("--heatmap", default=None, metavar="SHAPE",
                        help="render the per-point errors of this shape")
    parser.add_argument("--heatmap-png", type=Path, default=None,
                        help="PNG of the heat-map (default: SHAPE-errors.png)")
    parser.add_argument("--max-queries", type=positive_int, default=None, metavar="N",
                        help="evaluate at most N query points per shape (seeded subsample)")
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="seed of the query subsample")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _fail(message: str) -> int:
    print(f"hsurf: error: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from ..engine import Engine
    from ..errors import PointCloudFileError
    from ..evaluation import (
        evaluate,
        evaluate_shape,
        format_report,
        needed_points,
        plot_pgp_curves,
        plot_shape_heatmap,
        write_json,
    )
    from ..io.atomic import check_destination
    from ..training.data.pcpnet import PcpnetFormatError, missing_shapes, read_shape

    if not args.folder.is_dir():
        return _fail(f"folder not found: {args.folder}")
    if args.heatmap_png is not None and args.heatmap is None:
        return _fail("--heatmap-png needs --heatmap SHAPE")
    if args.heatmap is not None and missing_shapes(args.folder, [args.heatmap]):
        return _fail(f"--heatmap: shape {args.heatmap} is not in {args.folder}")
    wants_plot = args.plot is not None or args.heatmap is not None
    if wants_plot and importlib.util.find_spec("matplotlib") is None:
        return _fail("--plot and --heatmap need matplotlib: pip install 'hsurf[eval]'")
    heatmap_png = None
    if args.heatmap is not None:
        heatmap_png = args.heatmap_png or Path(f"{args.heatmap}-errors.png")
    for option, path in (("--json", args.json), ("--plot", args.plot),
                         ("--heatmap-png", heatmap_png)):
        try:  # before the evaluation, not after it
            if path is not None:
                check_destination(path)
        except PointCloudFileError as exc:
            return _fail(f"{option} {exc}")

    engine = Engine(model=args.model, threads=args.threads, mode="per-point",
                    fast_smoothing=args.fast_smoothing,
                    fast_smoothing_min=args.fast_smoothing_min,
                    fast_seed_share=args.fast_seed_share)
    engine.mode = resolve_mode(args.mode, engine.has_fast_mode, args.quiet)
    if args.heatmap is not None:  # a shape too small fails now, not after the evaluation
        try:
            shape = read_shape(args.folder, args.heatmap, finite_normals=False)
        except PcpnetFormatError as exc:
            return _fail(str(exc))
        needed = needed_points(engine, args.pca_k)
        if len(shape) < needed:
            return _fail(f"--heatmap: {args.heatmap} has {len(shape)} points; evaluating "
                         f"needs {needed}")
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    options = dict(engine=engine, pca_k=args.pca_k, max_queries=args.max_queries,
                   seed=args.seed, threads=args.threads)
    try:
        result = evaluate(args.folder, args.lists, log=log, **options)
    except (FileNotFoundError, PcpnetFormatError) as exc:
        return _fail(str(exc))
    model = result.model or {}
    print(f"model: {model.get('label')} ({model.get('path') or 'bytes'}), "
          f"patch size {model.get('patch_size')}, mode {model.get('mode')}")
    print(f"folder: {args.folder}")
    print(format_report(result))

    if args.json is not None:
        write_json(result, args.json)
        print(f"wrote {args.json}")
    if args.plot is not None:
        plot_pgp_curves(result, args.plot)
        print(f"wrote {args.plot}")
    if args.heatmap is not None:
        output = heatmap_png
        evaluated = result.shapes.get(args.heatmap)
        if evaluated is None:
            evaluated = evaluate_shape(shape, **options)
        plot_shape_heatmap(evaluated, shape.points, output)
        print(f"wrote {output}")
    return 0
