"""``hsurf normals INPUT -o OUTPUT``: normals of a point-cloud file.

Reads any format hsurf knows, estimates unit normals with the model (all points with finite
coordinates; others get NaN normals), optionally orients them, and writes OUTPUT atomically
with every input attribute kept where the output format can hold it.

With several LAS/LAZ inputs, a folder or a glob pattern (or with ``--scheduler`` or
``--workers``), OUTPUT is a folder: the tiles run as tasks of :mod:`hsurf.distributed`, on a
Dask cluster or a local process pool, one output per input under the same name.
"""

from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path

import numpy as np

from ..io.formats import normal_outputs
from ._argtypes import non_negative_int, positive_float, positive_int
from ._mode import resolve_mode

NAME = "normals"
HELP = "estimate normals of a point-cloud file"

ORIENTATIONS = ("none", "viewpoint", "mst", "up")


def _path(text: str) -> Path:
    """A path argument; an empty one (an unset shell variable) would mean the working folder."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path (an unset shell variable?)")
    return Path(text)


def _viewpoint(text: str) -> np.ndarray:
    try:  # float() would take "1_0" as 10
        values = [] if "_" in text else [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not np.isfinite(values).all():
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers), got {text!r}")
    return np.array(values, dtype=np.float64)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..engine import (
        DEFAULT_FAST_COVERAGE,
        DEFAULT_FAST_SMOOTHING,
        DEFAULT_FAST_SMOOTHING_MIN,
        DEFAULT_MEMORY_BUDGET_MB,
        MODES,
    )

    parser.add_argument("input", type=_path, nargs="+",
                        help="point cloud: .xyz .txt .pts .csv .ply .las .laz .pcd .npy .bin "
                             ".e57; "
                             "or LAS/LAZ tiles: several files, folders or quoted glob patterns")
    parser.add_argument("-o", "--output", type=_path, required=True,
                        help=f"result with normals: {normal_outputs()}; for tiles, the "
                             "output folder")
    parser.add_argument("--model", type=Path, default=None,
                        help="ONNX model (default: the one shipped with hsurf)")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="CPU threads (default: all this process may use)")
    parser.add_argument("--batch-size", type=positive_int, default=None,
                        help="patches per network call (default: chosen from --memory-budget)")
    parser.add_argument("--memory-budget", type=positive_float, default=DEFAULT_MEMORY_BUDGET_MB,
                        metavar="MB",
                        help="working memory of the run, MiB (default "
                             f"{DEFAULT_MEMORY_BUDGET_MB}); a quarter goes to each network "
                             "batch. LAS/LAZ to LAS/LAZ runs out of core in spatial tiles "
                             "within it, whatever the file size")
    parser.add_argument("--orient", choices=ORIENTATIONS, default=None,
                        help="orient the normals: towards a viewpoint, consistently over a "
                             "minimum spanning tree (Hoppe 1992), or upwards (n_z >= 0, for "
                             "airborne scans). Default: 'viewpoint' when "
                             "--viewpoint is given or the input is a LiDAR .bin scan (4 or 5 "
                             "columns; the sensor is at the origin) or an E57 file whose "
                             "scans have poses (each point towards its own scanner), else "
                             "'none'")
    parser.add_argument("--viewpoint", type=_viewpoint, default=None, metavar="X,Y,Z",
                        help="sensor position for --orient viewpoint (default: the origin for "
                             ".bin scans, the VIEWPOINT of a .pcd file, each scan's position "
                             "in an E57 file); write "
                             "--viewpoint=-1,2,3 when X is negative")
    parser.add_argument("--trajectory", type=Path, default=None, metavar="FILE",
                        help="a moving sensor's trajectory (any point-cloud file hsurf reads: "
                             "positions and a time column such as gps_time, time or t): each "
                             "normal faces where the sensor was at the point's time (LAS "
                             "gps_time); implies --orient viewpoint")
    parser.add_argument("--bin-columns", type=positive_int, default=4, metavar="N",
                        help="float32 values per point of a .bin input: 4 = KITTI/Velodyne "
                             "x y z intensity (default), 5 = nuScenes x y z intensity ring")
    parser.add_argument("--mode", choices=MODES, default="auto",
                        help="'fast': patch-to-patch (each patch predicts the normals of its "
                             "nearest points; many times faster, and with the shipped model "
                             "more accurate); 'per-point': one patch per point (the published "
                             "method); 'auto' (default): fast when the model has that head, "
                             "else per-point")
    parser.add_argument("--fast", dest="mode", action="store_const", const="fast",
                        help="same as --mode fast; a model without the head falls back to "
                             "per-point mode with a note")
    parser.add_argument("--per-point", dest="mode", action="store_const", const="per-point",
                        help="same as --mode per-point")
    parser.add_argument("--fast-coverage", type=positive_int, default=None, metavar="N",
                        help=f"fast mode: patches covering each point (default "
                             f"{DEFAULT_FAST_COVERAGE}, at most the model's point head; each "
                             "step up costs about as much as coverage 1 again and is a little "
                             "more accurate)")
    parser.add_argument("--fast-smoothing", type=non_negative_int,
                        default=DEFAULT_FAST_SMOOTHING, metavar="K",
                        help=f"fast mode: bilateral smoothing of the normals over each point's "
                             f"K nearest points, edges kept (default {DEFAULT_FAST_SMOOTHING}; "
                             "0: none)")
    parser.add_argument("--fast-smoothing-min", type=non_negative_int,
                        default=DEFAULT_FAST_SMOOTHING_MIN, metavar="K",
                        help="fast mode: adaptive smoothing, each point's K chosen between this "
                             "and --fast-smoothing from its local noise: the smaller on smooth "
                             f"surfaces, where it keeps fine detail (default "
                             f"{DEFAULT_FAST_SMOOTHING_MIN}; 0: a fixed K)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar and no summary")
    tiles = parser.add_argument_group(
        "tiles", "LAS/LAZ tiles of one scene, with exact halos across tiles (hsurf.distributed)")
    tiles.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="Dask scheduler address (e.g. tcp://host:8786); default: a local "
                            "process pool")
    tiles.add_argument("--workers", type=positive_int, default=None, metavar="N",
                       help="processes of the local pool (default: CPUs / --threads)")
    tiles.add_argument("--retries", type=non_negative_int, default=2, metavar="N",
                       help="extra attempts for a failing tile (default 2)")
    tiles.add_argument("--split-points", type=positive_int, default=None, metavar="N",
                       help="cut files with more points into spatial cells, one task each "
                            "(default 10,000,000)")
    tiles.add_argument("--independent", action="store_true",
                       help="every file is a scene of its own (no halo from other files)")
    tiles.add_argument("--scratch", type=Path, default=None, metavar="DIR",
                       help="where tasks spill points (default: inside the output folder)")


def _check_viewpoint_used(method: str, args: argparse.Namespace) -> None:
    """InputError for a --viewpoint or --trajectory that the orientation `method` would
    ignore, or for both at once."""
    from ..errors import InputError

    for option, value in (("--viewpoint", args.viewpoint), ("--trajectory", args.trajectory)):
        if value is not None and method != "viewpoint":
            raise InputError(f"{option} is only used by --orient viewpoint, not --orient "
                             f"{method}")
    if args.viewpoint is not None and args.trajectory is not None:
        raise InputError("--viewpoint and --trajectory both give the sensor position: give one")


def _sensor(args: argparse.Namespace):
    """The sensor the options give: the --trajectory file read as a hsurf.Trajectory, else
    the --viewpoint (None without either)."""
    from ..trajectory import Trajectory

    return args.viewpoint if args.trajectory is None else Trajectory.read(args.trajectory)


def _orientation(args: argparse.Namespace, attributes: dict) -> tuple[str, np.ndarray | None]:
    """The orientation method and viewpoint for this run."""
    from ..errors import InputError

    lidar_bin = args.input.suffix.lower() == ".bin" and args.bin_columns in (4, 5)
    scans = args.input.suffix.lower() == ".e57" and (  # the file places its scanners
        "_scan_origins" in attributes or "_viewpoint" in attributes)
    method = args.orient
    if method is None:
        given = args.viewpoint is not None or args.trajectory is not None
        method = "viewpoint" if given or lidar_bin or scans else "none"
    viewpoint = args.viewpoint
    _check_viewpoint_used(method, args)
    if args.trajectory is not None:
        from ..trajectory import point_times

        times = point_times(attributes, str(args.input))
        return method, _sensor(args).positions_at(times, str(args.input))
    if method == "viewpoint" and viewpoint is None and "_scan_origins" in attributes:
        return method, np.asarray(attributes["_scan_origins"])[attributes["scan"]]
    if method == "viewpoint" and viewpoint is None:
        viewpoint = attributes.get("_viewpoint")
        if viewpoint is None:
            raise InputError(
                f"--orient viewpoint needs --viewpoint X,Y,Z: {args.input} states no sensor "
                "position"
            )
        viewpoint = np.asarray(viewpoint, dtype=np.float64)
    return method, viewpoint


class _Progress:
    """A tqdm bar of points done, points/s and ETA fed by Engine's progress(done, total)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="pt", unit_scale=True, desc="normals",
                            file=sys.stderr, dynamic_ncols=True, smoothing=0.1)

    def __call__(self, done: int, total: int) -> None:
        if self.bar is not None:
            if self.bar.total != total:
                self.bar.total = total
            self.bar.update(done - self.bar.n)

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()


def _is_tiles_run(args: argparse.Namespace) -> bool:
    """Several inputs, a folder, a glob pattern, or a tiles option: the hsurf.distributed path."""
    first = args.input[0]
    return (len(args.input) > 1 or args.scheduler is not None or args.workers is not None
            or first.is_dir() or (not first.exists() and glob.has_magic(str(first))))


def run(args: argparse.Namespace) -> int:
    from .. import io
    from ..errors import InputError

    if _is_tiles_run(args):
        return _run_tiles(args)
    args.input = args.input[0]
    output_format = io.check_output(args.output, normals=True)
    las = (".las", ".laz")
    if args.input.suffix.lower() in las and args.output.suffix.lower() in las:
        return _run_las(args)
    points, attributes = io.read(args.input, columns=args.bin_columns)
    method, viewpoint = _orientation(args, attributes)
    engine = _engine(args)
    finite = np.isfinite(points).all(axis=1)
    if output_format.finite_only and not finite.all():
        raise InputError(
            f"{args.input}: {int((~finite).sum())} points have NaN or infinite coordinates, "
            f"which {args.output.suffix} cannot store; write "
            f"{normal_outputs(non_finite=True)} instead"
        )
    if len(points) == 0:  # as for LAS to LAS: an empty cloud gives an empty cloud
        io.write(args.output, points, np.zeros((0, 3), np.float32), attributes)
        if not args.quiet:
            print(f"0 points (an empty cloud) -> {args.output}")
        return 0
    usable = points if finite.all() else points[finite]
    if len(usable) < engine.patch_size:
        raise InputError(
            f"{args.input}: {len(usable)} points with finite coordinates; the model needs at "
            f"least {engine.patch_size} (its patch size)"
        )
    start = time.perf_counter()
    show = not args.quiet and sys.stderr.isatty()
    with _Progress(len(usable), show) as progress:
        estimated = engine.estimate(usable, progress=progress)
    seconds = time.perf_counter() - start
    if method != "none":
        if viewpoint is not None and viewpoint.ndim == 2 and not finite.all():
            viewpoint = viewpoint[finite]  # one sensor position per point
        estimated = _orient(usable, estimated, method, viewpoint)
    normals = estimated
    if not finite.all():
        normals = np.full(points.shape, np.nan, dtype=np.float32)
        normals[finite] = estimated
    io.write(args.output, points, normals, attributes)
    if not args.quiet:
        rate = len(usable) / max(seconds, 1e-9)
        skipped = len(points) - len(usable)
        note = f", {skipped:,} non-finite points skipped" if skipped else ""
        print(f"{len(points):,} points, {seconds:.1f} s ({rate:,.0f} points/s), mode "
              f"{engine.mode}, orientation {method}{note} -> {args.output}")
    return 0


def _engine(args: argparse.Namespace):
    """The Engine for this run, in the mode asked for (see _resolve_mode)."""
    from ..engine import Engine

    engine = Engine(model=args.model, threads=args.threads, batch_size=args.batch_size,
                    memory_budget_mb=args.memory_budget / 4, fast_coverage=args.fast_coverage,
                    fast_smoothing=args.fast_smoothing,
                    fast_smoothing_min=args.fast_smoothing_min)
    engine.mode = _resolve_mode(args, engine.has_fast_mode)
    return engine


def _resolve_mode(args: argparse.Namespace, has_fast_mode: bool) -> str:
    """'fast' or 'per-point' (see _mode.resolve_mode)."""
    return resolve_mode(args.mode, has_fast_mode, args.quiet)


def _las_orientation(args: argparse.Namespace, what: str) -> str:
    """The orientation method of a LAS run (LAS files state no sensor position)."""
    from ..errors import InputError

    given = args.viewpoint is not None or args.trajectory is not None
    method = args.orient or ("viewpoint" if given else "none")
    _check_viewpoint_used(method, args)
    if method == "viewpoint" and not given:
        raise InputError(f"--orient viewpoint needs --viewpoint X,Y,Z for {what}")
    return method


def _run_las(args: argparse.Namespace) -> int:
    """LAS/LAZ to LAS/LAZ out of core (hsurf.scene.process_las), every dimension kept."""
    from .. import io
    from ..scene import process_las

    if not args.input.is_file():
        raise io.PointCloudFileError(f"{args.input}: no such file")
    method = _las_orientation(args, str(args.input))
    sensor = _sensor(args)
    engine = _engine(args)
    show = not args.quiet and sys.stderr.isatty()
    start = time.perf_counter()
    with _Progress(0, show) as progress:
        summary = process_las(args.input, args.output, engine,
                              memory_budget_mb=args.memory_budget,
                              orient=None if method == "none" else method,
                              viewpoint=sensor, progress=progress)
    seconds = time.perf_counter() - start
    if not args.quiet:
        print(f"{summary.points:,} points in {summary.tiles} tile(s), {seconds:.1f} s "
              f"({summary.points / max(seconds, 1e-9):,.0f} points/s), mode {engine.mode}, "
              f"orientation {method} -> {args.output}")
    return 0


def _run_tiles(args: argparse.Namespace) -> int:
    """LAS/LAZ tiles to OUTPUT_DIR (hsurf.distributed.process_tiles); 1 when a tile failed."""
    from ..distributed import DEFAULT_SPLIT_POINTS, find_inputs, process_tiles
    from ..engine import Engine
    from ..errors import InputError

    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers sizes the local pool; with --scheduler the cluster's "
                         "workers run the tiles")
    if args.batch_size is not None:
        raise InputError("--batch-size is not used for tiles; --memory-budget sizes batches")
    if args.output.suffix.lower() in (".las", ".laz") and not args.output.is_dir():
        raise InputError(f"{args.output}: with tiles, -o names the output folder")
    method = _las_orientation(args, "tiles")
    sensor = _sensor(args)
    inputs = find_inputs(args.input)
    mode = args.mode
    if mode == "fast":  # --fast with a model without a point head: per-point, with a note
        mode = _resolve_mode(
            args, Engine(model=args.model, threads=1, memory_budget_mb=16).has_fast_mode)
    show = not args.quiet and sys.stderr.isatty()
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=len(inputs), unit="file", desc="tiles", file=sys.stderr,
                   dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        summary = process_tiles(
            inputs, args.output, model=args.model, scheduler=args.scheduler,
            workers=args.workers, threads_per_worker=args.threads or 1,
            memory_budget_mb=args.memory_budget, mode=mode, retries=args.retries,
            fast_coverage=args.fast_coverage, fast_smoothing=args.fast_smoothing,
            fast_smoothing_min=args.fast_smoothing_min, progress=progress,
            orient=None if method == "none" else method,
            viewpoint=sensor, split_points=args.split_points or DEFAULT_SPLIT_POINTS,
            independent=args.independent, scratch_dir=args.scratch,
        )
    finally:
        if bar is not None:
            bar.close()
    for failure in summary.failed:
        print(f"hsurf: tile failed after {failure.attempts} attempt(s): {failure.input}: "
              f"{failure.error}", file=sys.stderr)
    if not args.quiet:
        rate = summary.points / max(summary.seconds, 1e-9)
        print(f"{len(summary.done)} file(s) done, {len(summary.skipped)} already done, "
              f"{len(summary.failed)} failed; {summary.points:,} points, {summary.seconds:.1f} s "
              f"({rate:,.0f} points/s), mode {summary.mode}, orientation {method} -> {args.output}")
    return 1 if summary.failed else 0


def _orient(points: np.ndarray, normals: np.ndarray, method: str,
            viewpoint: np.ndarray | None) -> np.ndarray:
    """Oriented (N, 3) float32 normals via hsurf.orient.orient_normals (rows of NaN kept)."""
    from ..orient import orient_normals

    valid = np.isfinite(normals).all(axis=1)
    if valid.all():
        return np.asarray(orient_normals(points, normals, method=method, viewpoint=viewpoint),
                          dtype=np.float32)
    out = normals.copy()
    if viewpoint is not None and viewpoint.ndim == 2:
        viewpoint = viewpoint[valid]
    out[valid] = orient_normals(points[valid], normals[valid], method=method,
                                viewpoint=viewpoint)
    return out
