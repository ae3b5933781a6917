"""Normals of many LAS/LAZ tiles, or of one huge file cut into tiles, as tasks on a Dask
cluster or a local process pool, with results equal to a single-machine run.

**Scene.** The inputs together form one scene (the tiles of a survey; with
``independent=True`` every file is its own scene). The client reads every input's LAS header
once and builds an index of their bounding boxes (widened by one coordinate quantum, so header
rounding cannot hide a point). A file with more than `split_points` points is cut into a grid
of spatial cells, one task each, and a last task writes its output.

**Halo and exactness.** A task gathers, from every file whose box meets it, the points inside
its core box widened by a halo (from the header density, twice the width scene.py starts
with), then runs :mod:`hsurf.scene`'s tile runner on them with its exactness rule unchanged:
a point is estimated only when its P-th neighbour lies closer than the edge of the region it
was gathered from, else its region is widened until it passes. A region that reaches beyond
what the task gathered (clipped to the files' boxes, so the scene's outer edge needs no data)
leaves its points for later; once the rest is done the task gathers a box holding all such
regions, each reaching twice as far, and finishes them there (points already estimated are
kept), as often as needed. Global point indices (files in sorted order, points in file order) keep
kNN ties breaking by index as in one run. Results therefore equal ``process_las`` on the
merged scene up to float32 rounding of local coordinates and exact-distance ties.

**Done records.** After a task writes its output atomically it writes, atomically too, a JSON
record in ``OUTPUT_DIR/.hsurf/done/<name>.json``: the input's size, mtime and point count, the
model's SHA-256, the options, the region gathered and the size and mtime of every file read.
An output is done when its record matches the current inputs (no input changed, none added
or removed that meets the region), the output's size matches and its header's point count
equals the input's. A re-run skips done outputs; cells of split files are recorded the same
way under ``.hsurf/parts/`` until their file's output is written (without the orientation,
which only the file's last step applies, so a new viewpoint or trajectory keeps them). A file
that fails loses the output and record an earlier run made of it: no output in the folder
disagrees with the latest run.

**Retries.** On Dask, tasks are submitted with ``retries=`` (a worker that dies is replaced
and its task rescheduled by Dask itself, up to ``distributed.scheduler.allowed-failures``). The
local pool retries a failed task itself, and after a worker process dies starts a new pool and
runs the tasks in flight again (each charged one attempt). A file that keeps failing is listed
in :attr:`Summary.failed` with its error; the others complete. An error about the data itself
(an :class:`~hsurf.InputError` or :class:`~hsurf.PointCloudFileError` not caused by an
``OSError``, such as a damaged file) would repeat, so it fails the file at once, unretried.

**Model.** Workers build one :class:`~hsurf.Engine` per process and reuse it for every task
(cached by the model's SHA-256 and the engine options); the worker checks that the model file
it reads has the client's hash. A model given as bytes is written to ``.hsurf/`` in the output
folder, which workers must reach anyway.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import socket
import tempfile
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import scene
from ._validation import check_mode, viewpoint_for
from .engine import (
    DEFAULT_FAST_SMOOTHING,
    DEFAULT_FAST_SMOOTHING_FIT,
    DEFAULT_FAST_SMOOTHING_MIN,
    Engine,
)
from .errors import InputError, ModelError, PointCloudFileError, require
from .io import las as las_io
from .io.atomic import (
    atomic_output,
    check_replaceable,
    remove_stale_temporaries,
)
from .trajectory import TimeSpan, Trajectory

__all__ = ["DEFAULT_SPLIT_POINTS", "Summary", "TileFailure", "TileResult", "find_inputs",
           "process_tiles"]

#: Files with more points than this are cut into spatial cells, one task each.
DEFAULT_SPLIT_POINTS = 10_000_000
#: Hidden folder in the output folder: done records, cell results, run files.
WORK_FOLDER = ".hsurf"

_FORMAT = 1  # version of the records and the run context
_SUFFIXES = (".las", ".laz")
_PART = np.dtype([("idx", "<i8"), ("normal", "<f4", (3,))])  # a cell's result, per point
_ENGINE_CACHE_SIZE = 4


@dataclass(frozen=True)
class TileResult:
    """One output written by this run.

    Attributes:
        input, output: the files.
        points: points in the file.
        seconds: task time (summed over a split file's cells).
        worker: ``host:pid`` of the process that wrote the output.
        model_loads: times the worker process(es) loaded this model (1 when the cache works;
            0 when only a split file's last step ran, which needs no model).
        widened: times a task had to gather a wider halo.
        files_read: input files whose points the task(s) read (the file itself included).
        cells: tasks the file was cut into (1 when not split).
    """

    input: Path
    output: Path
    points: int
    seconds: float
    worker: str
    model_loads: int
    widened: int
    files_read: int
    cells: int = 1


@dataclass(frozen=True)
class TileFailure:
    """An input whose output could not be made: its error (``Type: message``), the attempts
    made and the last traceback (empty for errors found on the client)."""

    input: Path
    error: str
    attempts: int
    traceback: str = ""


@dataclass(frozen=True)
class Summary:
    """What :func:`process_tiles` did. ``done`` lists outputs written now, ``skipped`` the
    inputs whose output was already done, ``failed`` those that kept failing; ``mode`` is the
    engine mode the tiles ran in (``"auto"`` resolved to ``"fast"`` or ``"per-point"``)."""

    done: tuple[TileResult, ...]
    skipped: tuple[Path, ...]
    failed: tuple[TileFailure, ...]
    seconds: float
    mode: str

    @property
    def ok(self) -> bool:
        """True when no input failed."""
        return not self.failed

    @property
    def points(self) -> int:
        """Points processed by this run."""
        return sum(r.points for r in self.done)


# ---------------------------------------------------------------------------------------------
# Public API


def find_inputs(inputs: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[Path]:
    """LAS/LAZ files named by `inputs`: files, folders (their ``*.las``/``*.laz``, not recursive)
    or glob patterns (``**`` recursive), one or several; sorted, absolute, without duplicates.

    Raises:
        InputError: a name that matches nothing, a file that is not .las/.laz, or no file.
    """
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    found: set[Path] = set()
    for item in items:
        path = Path(item)
        if path.is_dir():
            matches = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in _SUFFIXES]
        elif path.is_file():
            if path.suffix.lower() not in _SUFFIXES:
                raise InputError(f"{path}: not a LAS/LAZ file (.las or .laz)")
            matches = [path]
        elif glob.has_magic(str(item)):
            matches = [Path(p) for p in glob.glob(str(item), recursive=True)]
            matches = [p for p in matches if p.is_file() and p.suffix.lower() in _SUFFIXES]
            if not matches:
                raise InputError(f"{item}: no LAS/LAZ file matches")
        else:
            raise InputError(f"{path}: no such file or folder")
        found.update(Path(os.path.abspath(p)) for p in matches)  # links keep their names
    if not found:
        folders = [str(item) for item in items if Path(item).is_dir()]
        where = f" in {', '.join(folders)}" if folders else ""
        raise InputError(f"no LAS/LAZ input found{where}: a folder is read as LAS/LAZ tiles "
                         "(its *.las and *.laz); give other formats one file at a time")
    return sorted(found, key=str)


def process_tiles(
    inputs: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    output_dir: str | os.PathLike[str],
    model: str | os.PathLike[str] | bytes | None = None,
    scheduler: Any = None,
    workers: int | None = None,
    threads_per_worker: int = 1,
    memory_budget_mb: float = 1024,
    mode: str = "auto",
    retries: int = 2,
    progress: Callable[[int, int], None] | None = None,
    *,
    orient: str | None = None,
    viewpoint: object = None,
    split_points: int = DEFAULT_SPLIT_POINTS,
    independent: bool = False,
    fast_coverage: int | None = None,
    scratch_dir: str | os.PathLike[str] | None = None,
    fast_smoothing: int = DEFAULT_FAST_SMOOTHING,
    fast_smoothing_min: int = DEFAULT_FAST_SMOOTHING_MIN,
) -> Summary:
    """Normals of LAS/LAZ tiles: ``OUTPUT_DIR/<input name>`` per input, every dimension kept
    and float32 ``NormalX/Y/Z`` added (as :func:`hsurf.scene.process_las` writes them).

    Args:
        inputs: files, folders or glob patterns (see :func:`find_inputs`).
        output_dir: folder of the outputs (created if missing; its parent must exist). On a
            cluster it must be the same shared folder for every worker, as must the inputs.
        model: ONNX model path (read by the workers at that path), its bytes, or None for
            the model shipped with hsurf (each worker's copy must be the client's).
        scheduler: a Dask scheduler address (``"tcp://host:8786"``) or a
            ``distributed.Client``; None runs a local process pool.
        workers: processes of the local pool (default: CPUs / `threads_per_worker`); not
            used with a scheduler.
        threads_per_worker: threads of each task's Engine (kNN and ONNX Runtime).
        memory_budget_mb: working memory of one task (a quarter goes to network batches).
        mode: ``"per-point"``, ``"fast"`` (needs a model with a point head) or ``"auto"``
            (fast when the model has a point head), as in :class:`Engine`.
        retries: extra attempts for a task that fails.
        progress: ``progress(done, total)`` in files (done, skipped or failed), on the client.
        orient: None, ``"viewpoint"`` (normals face `viewpoint`, default the origin) or
            ``"up"`` (n_z >= 0);
            ``"mst"`` needs the whole scene at once and is refused.
        viewpoint: (3,) sensor position in file coordinates, or a :class:`hsurf.Trajectory`
            (each normal faces the sensor at the point's ``gps_time``; every input needs a
            point format with GPS time, and a file whose times reach beyond the trajectory
            fails, before its estimation, with that message; a new trajectory redoes the
            outputs of a resumed run).
        split_points: files with more points are cut into about ``points / split_points``
            spatial cells processed as separate tasks.
        independent: process every file as a scene of its own (no halo from other files).
        scratch_dir: where tasks spill their points (default: ``.hsurf/run-*`` in
            `output_dir`; a node-local disk is faster on a cluster).
        fast_coverage: in fast mode, patches covering each point (see :class:`Engine`; None:
            its default).
        fast_smoothing: in fast mode, neighbours of the normals' smoothing (see
            :class:`Engine`; 0: none).
        fast_smoothing_min: in fast mode, the smallest k of the adaptive smoothing (see
            :class:`Engine`; 0: a fixed k).
    Returns:
        A :class:`Summary`; failures are listed there, not raised.
    Raises:
        InputError: bad options, no inputs, inputs with the same name, an output folder that
            holds an input.
        ModelError: a bad model, or ``mode="fast"`` with a model without a point head.
        MissingDependencyError: a `scheduler` without dask.distributed installed.
    """
    start = time.perf_counter()
    options = _check_options(mode, retries, threads_per_worker, memory_budget_mb, orient,
                             viewpoint, split_points, workers, scheduler)
    if scheduler is not None:
        require("distributed", "distributed", "a Dask scheduler")
    paths = find_inputs(inputs)
    out = Path(output_dir).resolve()
    _check_names(paths, out)
    laz = next((path for path in paths if path.suffix.lower() == ".laz"), None)
    if laz is not None:  # each output is written in its input's format
        las_io.check_laz_backend(out / laz.name)
    if not out.parent.is_dir():
        raise PointCloudFileError(f"{out}: the parent folder {out.parent} does not exist")
    if out.exists() and not out.is_dir():
        raise PointCloudFileError(f"{out}: not a folder (the output of tiles is a folder)")
    # Everything that can be checked on the client is, before the output folder is touched:
    # the model (and mode, coverage, smoothing), the headers, and the budget for them.
    data, engine = _load_model(model, mode, fast_coverage, fast_smoothing, fast_smoothing_min,
                               float(memory_budget_mb) / 4)
    mode, fast_coverage = engine.mode, engine.fast_coverage
    options["mode"] = mode
    files, failed = _build_index(paths, independent)
    if files:
        _budget({"memory_budget_mb": float(memory_budget_mb)}, engine, files)
    untimed = [f["path"] for f in files if not f["gps_time"]]
    if isinstance(viewpoint, Trajectory) and untimed:
        raise InputError(f"orienting by a trajectory needs each point's gps_time; "
                         f"{len(untimed)} input(s) have a point format without it: "
                         f"{', '.join(untimed[:3])}{' ...' if len(untimed) > 3 else ''}")
    # Connected before the output folder is made: an unreachable scheduler leaves nothing.
    backend = _backend(scheduler, workers, threads_per_worker, retries)
    run_dir = scratch = None
    try:
        with backend:  # left (its processes stopped) before the run's folders are removed
            out.mkdir(exist_ok=True)
            work = out / WORK_FOLDER
            for sub in ("done", "parts"):
                (work / sub).mkdir(parents=True, exist_ok=True)
            _remove_dead_runs(work)
            model_ref = _model_reference(model, data, work)
            run_dir = work / f"run-{uuid.uuid4().hex[:12]}"
            run_dir.mkdir()
            scratch = Path(scratch_dir).resolve() if scratch_dir is not None else run_dir
            context = {
                "format": _FORMAT,
                "output_dir": str(out),
                "files": files,
                "model": model_ref,
                "engine": {"threads": int(threads_per_worker),
                           "memory_budget_mb": float(memory_budget_mb) / 4, "mode": mode,
                           "fast_coverage": int(fast_coverage),
                           "fast_smoothing": int(fast_smoothing),
                           "fast_smoothing_min": int(fast_smoothing_min)},
                "memory_budget_mb": float(memory_budget_mb),
                "options": options,
                "independent": bool(independent),
                "split_points": int(split_points),
                "scratch": str(scratch),
                "run": run_dir.name,
                "client": _client_identity(),
            }
            if isinstance(viewpoint, Trajectory):  # read by the workers, from the shared folder
                context["trajectory"] = str(run_dir / "trajectory.npy")
                np.save(context["trajectory"],
                        np.column_stack([viewpoint.times, viewpoint.positions]))
            context_path = run_dir / "context.json"
            _write_json(context_path, context)
            runner = _Orchestrator(context, str(context_path), retries, progress)
            for failure in failed:
                runner.fail_now(failure)
            runner.plan()
            runner.run(backend)
    finally:
        if run_dir is not None:
            shutil.rmtree(run_dir, ignore_errors=True)
            if scratch != run_dir:
                _remove_task_folders(scratch, run_dir.name)
            _remove_stale_temporaries(out, [Path(f["path"]).name for f in files])
    return Summary(tuple(runner.done), tuple(runner.skipped),
                   tuple(sorted(runner.failed.values(), key=lambda f: str(f.input))),
                   time.perf_counter() - start, mode)


# ---------------------------------------------------------------------------------------------
# Client: options, index, records


def _check_options(mode: str, retries: int, threads: int, budget: float, orient: str | None,
                   viewpoint: object, split_points: int, workers: int | None,
                   scheduler: Any) -> dict[str, Any]:
    """The options that change results (recorded with each output), after checking all."""
    check_mode(mode)
    for name, value in (("retries", retries), ("threads_per_worker", threads),
                        ("split_points", split_points)):
        least = 0 if name == "retries" else 1
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise InputError(f"{name} must be an integer >= {least}, not {value!r}")
    if workers is not None:
        if scheduler is not None:
            raise InputError("workers is the size of the local pool; with a scheduler the "
                             "cluster's workers run the tasks")
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise InputError(f"workers must be a positive integer, not {workers!r}")
    if not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget > 0):
        raise InputError(f"memory_budget_mb must be a positive number, not {budget!r}")
    if orient == "mst":
        raise InputError("orient='mst' needs the whole scene at once; distributed runs "
                         "support orient=None or 'viewpoint'")
    if orient not in (None, "none", "viewpoint", "up"):
        raise InputError(f"orient must be None, 'viewpoint' or 'up', not {orient!r}")
    vp = viewpoint_for(orient, viewpoint)
    if isinstance(vp, Trajectory):
        digest = hashlib.sha256(vp.times.tobytes() + vp.positions.tobytes())
        return {"mode": mode, "viewpoint": None, "trajectory": digest.hexdigest()}
    options = {"mode": mode, "viewpoint": None if vp is None else [float(v) for v in vp]}
    if orient == "up":
        options["up"] = True
    return options


def _check_names(paths: list[Path], out: Path) -> None:
    names: dict[str, Path] = {}
    for path in paths:
        # Through links too: a linked folder, or a link to a file in the output folder.
        if out in (path.parent.resolve(), path.resolve().parent):
            raise InputError(f"{path}: the output folder {out} holds this input; choose "
                             "another output folder")
        if path.name in names:
            raise InputError(f"inputs {names[path.name]} and {path} have the same name; their "
                             f"outputs would both be {out / path.name}")
        names[path.name] = path


def _load_model(model: str | os.PathLike[str] | bytes | None, mode: str,
                fast_coverage: int | None, fast_smoothing: int, fast_smoothing_min: int,
                engine_budget_mb: float) -> tuple[bytes, Engine]:
    """The model's bytes and an Engine of it configured as the tasks' (budget included):
    a bad model, mode, coverage or smoothing fails here, once, on the client."""
    from .models import default_model_path

    if isinstance(model, (bytes, bytearray, memoryview)):
        data = bytes(model)
    else:
        source = default_model_path() if model is None else Path(model)
        try:
            data = source.read_bytes()
        except OSError as exc:
            raise ModelError(f"{source}: cannot read the model: {exc}") from exc
    engine = Engine(data, threads=1, memory_budget_mb=engine_budget_mb, mode=mode,
                    fast_coverage=fast_coverage, fast_smoothing=fast_smoothing,
                    fast_smoothing_min=fast_smoothing_min)
    return data, engine


def _model_reference(model: str | os.PathLike[str] | bytes | None, data: bytes,
                     work: Path) -> dict[str, Any]:
    """``{"path": str | None, "sha256": hex}`` of the model whose bytes are `data`: its path,
    None for the shipped model, or a copy in `work` when it was given as bytes."""
    digest = hashlib.sha256(data).hexdigest()
    if model is None:
        path = None  # each worker's own shipped model, checked against the hash
    elif isinstance(model, (bytes, bytearray, memoryview)):
        shipped = work / f"model-{digest[:16]}.onnx"
        if not shipped.is_file() or _sha256(shipped) != digest:
            with atomic_output(shipped) as tmp:
                tmp.write_bytes(data)
        path = str(shipped)
    else:
        path = str(Path(model).resolve())
    return {"path": path, "sha256": digest}


def _build_index(paths: list[Path], independent: bool
                 ) -> tuple[list[dict[str, Any]], list[TileFailure]]:
    """Header facts of every input (point count, widened box, stat, global index offset).
    Unless the files are `independent`, InputError when two state different coordinate
    systems: their points would serve as each other's halos."""
    laspy = scene._import_laspy()
    files, failed = [], []
    systems: list[tuple[Path, las_io.CoordinateSystem]] = []
    offset = 0
    for path in paths:
        try:
            las_io.check_record_counts(path)
            with las_io.panics_as_errors(path), laspy.open(path) as reader:
                header = reader.header
                # A truncated uncompressed file fails here, not in its neighbours' tasks.
                las_io.check_point_data(path, header)
                n = int(header.point_count)
                lo, hi = np.asarray(header.mins, float), np.asarray(header.maxs, float)
                scales = np.abs(np.asarray(header.scales, float))
                record = int(header.point_format.size)
                timed = "gps_time" in header.point_format.dimension_names
                system = las_io.CoordinateSystem.of(header)
        except Exception as exc:  # noqa: BLE001 - any unreadable header is reported
            failed.append(TileFailure(path, f"cannot read the LAS header: {_describe(exc)}", 1))
            continue
        other = next(((p, s) for p, s in systems if s.differs_from(system)), None)
        if other is not None and not independent:
            raise InputError(
                f"{other[0]} and {path} state different coordinate systems ({other[1].name} "
                f"and {system.name}); a tiles run takes its inputs as one scene, each file "
                "borrowing its neighbours' points, so reproject them to one system or process "
                "them independently (independent=True, --independent)")
        if system.wkt or system.geotiff:
            systems.append((path, system))
        if n and not (np.isfinite(lo).all() and np.isfinite(hi).all() and np.all(lo <= hi)):
            failed.append(TileFailure(path, f"the LAS header's bounds are invalid ({lo}, {hi})",
                                      1))
            continue
        tol = scales + 1e-9 * np.maximum(np.abs(lo), np.abs(hi))
        files.append({"path": str(path), "points": n, "offset": offset, "record": record,
                      "box": [float(v) for v in np.concatenate([lo - tol, hi + tol])],
                      "stat": _stat(path), "gps_time": timed})
        offset += n
    return files, failed


def _stat(path: str | os.PathLike[str]) -> list[int]:
    info = os.stat(path)
    return [int(info.st_size), int(info.st_mtime_ns)]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == _FORMAT else None


def _remove_earlier_output(out: Path, name: str) -> bool:
    """Removes the output that an earlier run made (it has a done record) of a file that
    failed in this run, and its record: no output left in the folder disagrees with the
    latest run. True when there was one."""
    record = _done_path(out, name)
    if not record.exists():
        return False
    for path in (out / name, record):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return True


def _done_path(out: Path, name: str) -> Path:
    return out / WORK_FOLDER / "done" / f"{name}.json"


def _parts_folder(out: Path, name: str) -> Path:
    return out / WORK_FOLDER / "parts" / name


def _fingerprint(context: dict[str, Any], f: dict[str, Any],
                 cells: list[int] | None) -> dict[str, Any]:
    """What a record must match: the input, the model, the options, the cell grid."""
    return {"format": _FORMAT, "input": f["path"], "stat": f["stat"], "points": f["points"],
            "model": context["model"]["sha256"], "options": context["options"],
            "fast_coverage": context["engine"].get("fast_coverage", 2),
            "fast_smoothing": context["engine"].get("fast_smoothing", 0),
            "fast_smoothing_fit": DEFAULT_FAST_SMOOTHING_FIT,  # the workers' Engine default
            "fast_smoothing_min": context["engine"].get("fast_smoothing_min", 0),
            "independent": context["independent"], "cells": cells}


def _part_fingerprint(context: dict[str, Any], f: dict[str, Any],
                      cells: list[int]) -> dict[str, Any]:
    """A cell's fingerprint: the file's, less the orientation (a cell holds its normals
    unoriented; the file's last step orients them), so a new viewpoint or trajectory keeps
    the cells."""
    fingerprint = _fingerprint(context, f, cells)
    fingerprint["options"] = {key: value for key, value in context["options"].items()
                              if key not in ("viewpoint", "trajectory", "up")}
    return fingerprint


def _record_valid(record: dict[str, Any] | None, expect: dict[str, Any],
                  context: dict[str, Any]) -> bool:
    """Whether a record matches `expect` and the files it read are the current ones."""
    if record is None or any(record.get(k) != v for k, v in expect.items()):
        return False
    regions = record.get("regions")
    read = record.get("read")
    if not isinstance(read, dict) or not isinstance(regions, list) \
            or not all(isinstance(r, list) and len(r) == 4 for r in regions):
        return False
    current = {f["path"]: f for f in context["files"]}
    for path, stat in read.items():
        if path not in current or current[path]["stat"] != stat:
            return False
    if not context["independent"]:  # an input added since that meets a region
        for f in context["files"]:
            if f["path"] not in read and f["points"] \
                    and any(_meets(f["box"], region) for region in regions):
                return False
    return True


def _meets(box: Any, region: Any) -> bool:
    """Whether a file's (6,) box meets an (x, y) region (x0, y0, x1, y1), both closed."""
    return bool(box[0] <= region[2] and box[3] >= region[0] and box[1] <= region[3]
                and box[4] >= region[1])


def _output_valid(context: dict[str, Any], f: dict[str, Any], cells: list[int] | None) -> bool:
    out = Path(context["output_dir"])
    name = Path(f["path"]).name
    record = _read_json(_done_path(out, name))
    if not _record_valid(record, _fingerprint(context, f, cells), context):
        return False
    output = out / name
    try:
        if output.stat().st_size != record.get("output_size"):
            return False
        laspy = scene._import_laspy()
        with laspy.open(output) as reader:
            return int(reader.header.point_count) == f["points"]
    except Exception:  # noqa: BLE001 - an unreadable output is simply not done
        return False


def _part_valid(context: dict[str, Any], f: dict[str, Any], cells: list[int], part: int) -> bool:
    folder = _parts_folder(Path(context["output_dir"]), Path(f["path"]).name)
    record = _read_json(folder / f"{part}.json")
    expect = dict(_part_fingerprint(context, f, cells), part=part)
    if not _record_valid(record, expect, context):
        return False
    try:
        return (folder / f"{part}.bin").stat().st_size == record["core_points"] * _PART.itemsize
    except (OSError, KeyError, TypeError):
        return False


def _remove_stale_temporaries(out: Path, names: list[str]) -> None:
    """Temporary files atomic writes of killed tasks left beside this run's outputs."""
    for name in names:
        remove_stale_temporaries(out, name)
        remove_stale_temporaries(out / WORK_FOLDER / "done", name + ".json")


def _client_identity() -> dict[str, Any]:
    """Who runs this client, as a run's context records it: host name and pid, and on Linux
    the kernel's boot id and the pid namespace (containers sharing the host's name, as with
    Docker's host network, have their own), so that a later run can judge whether it lives."""
    identity: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid()}
    with contextlib.suppress(OSError):
        identity["boot"] = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    with contextlib.suppress(OSError):
        identity["pid_namespace"] = os.readlink("/proc/self/ns/pid")
    return identity


def _client_is_dead(client: Any, own: dict[str, Any]) -> bool:
    """True when the client a run's context names (`client`) has surely ended, judged from
    this process (`own`, :func:`_client_identity`): same host and a boot of it that has
    ended since, or same host, boot and pid namespace and no process of that pid. A client of
    another host, or of another pid namespace (another container) of the same boot, or a
    record this cannot read, is not judged (False)."""
    if not isinstance(client, dict) or client.get("host") != own["host"]:
        return False  # another machine's (or an older version's) run: not ours to judge
    if "boot" in client and "boot" in own and client["boot"] != own["boot"]:
        return True  # the machine has restarted since
    if client.get("pid_namespace", own.get("pid_namespace")) != own.get("pid_namespace"):
        return False  # another container's: its pids are not ours to look up
    try:
        os.kill(int(client["pid"]), 0)
        return False  # still running
    except ProcessLookupError:
        return True
    except (OSError, KeyError, TypeError, ValueError, OverflowError):
        return False


def _remove_dead_runs(work: Path) -> None:
    """The run folders (and task scratch) of earlier runs whose client was killed before it
    could remove them (SIGKILL, the OOM killer, a restart of the machine), where that client
    ran on this machine (:func:`_client_is_dead`)."""
    own = _client_identity()
    for run_dir in work.glob("run-*"):
        context = _read_json(run_dir / "context.json")
        if not isinstance(context, dict) or not _client_is_dead(context.get("client"), own):
            continue
        scratch = Path(str(context.get("scratch", run_dir)))
        if scratch != run_dir:
            _remove_task_folders(scratch, run_dir.name)
        shutil.rmtree(run_dir, ignore_errors=True)


def _task_folder(context: dict[str, Any], name: str) -> Path:
    """A new scratch folder for one task on input `name`, named after the run, so that the
    client can find those that a stopped task left (:func:`_remove_task_folders`)."""
    scratch = Path(context["scratch"])
    scratch.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f"{name}.{context['run']}.", suffix=".hsurf-task",
                                 dir=scratch))


def _remove_task_folders(scratch: Path, run: str) -> None:
    """Scratch folders of this run's tasks that were stopped midway (a pool stopped by
    Ctrl-C); on a Dask cluster, only those on the client's own file system."""
    for stale in scratch.glob(f"*.{run}.*.hsurf-task"):
        shutil.rmtree(stale, ignore_errors=True)


def _describe(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _cells(f: dict[str, Any], split_points: int) -> list[int] | None:
    """The (gx, gy) grid a file is cut into, or None when it is one task."""
    n = int(f["points"])
    return _grid(f["box"], math.ceil(n / split_points)) if n > split_points else None


def _grid(box: list[float], cells: int) -> list[int]:
    """(gx, gy) with gx * gy >= `cells`, cells about square over the (x, y) box."""
    w, h = max(box[3] - box[0], 1e-12), max(box[4] - box[1], 1e-12)
    gx = int(np.clip(round(math.sqrt(cells * w / h)), 1, cells))
    return [gx, math.ceil(cells / gx)]


# ---------------------------------------------------------------------------------------------
# Client: scheduling


@dataclass
class _Job:
    kind: str  # "whole", "part" or "finalize"
    file: int
    part: int | None = None
    attempts: int = 0


@dataclass
class _FileState:
    cells: list[int] | None = None
    parts_left: set[int] = field(default_factory=set)
    part_results: list[dict[str, Any]] = field(default_factory=list)
    failed: bool = False


class _Orchestrator:
    """Plans the jobs (skipping done outputs and cells), runs them, collects the results."""

    def __init__(self, context: dict[str, Any], context_path: str, retries: int,
                 progress: Callable[[int, int], None] | None) -> None:
        self.context, self.context_path = context, context_path
        self.retries, self.progress = retries, progress
        self.files = context["files"]
        self.total = len(self.files)
        self.done: list[TileResult] = []
        self.skipped: list[Path] = []
        self.failed: dict[str, TileFailure] = {}
        self.state = [_FileState() for _ in self.files]
        self.queue: deque[_Job] = deque()

    def fail_now(self, failure: TileFailure) -> None:
        self.total += 1
        self.failed[str(failure.input)] = failure
        self._report()

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(len(self.done) + len(self.skipped) + len(self.failed), self.total)

    def plan(self) -> None:
        out = Path(self.context["output_dir"])
        for i, f in enumerate(self.files):
            cells = _cells(f, self.context["split_points"])
            self.state[i].cells = cells
            dst = out / Path(f["path"]).name
            try:  # a folder or device in its place: fail the file before any work
                check_replaceable(dst)
                in_the_way = None
            except PointCloudFileError as exc:
                in_the_way = f"{exc}; move it away"
            if in_the_way:
                self.state[i].failed = True
                self.failed[f["path"]] = TileFailure(Path(f["path"]), in_the_way, 1)
                self._report()
            elif _output_valid(self.context, f, cells):
                self.skipped.append(Path(f["path"]))
                self._report()
            elif cells is None:
                self.queue.append(_Job("whole", i))
            else:
                todo = [k for k in range(cells[0] * cells[1])
                        if not _part_valid(self.context, f, cells, k)]
                self.state[i].parts_left = set(todo)
                self.queue.extend(_Job("part", i, k) for k in todo)
                if not todo:
                    self.queue.append(_Job("finalize", i))

    def run(self, backend: _Backend) -> None:
        running: dict[Any, _Job] = {}
        try:
            while self.queue or running:
                while self.queue and len(running) < backend.capacity:
                    job = self.queue.popleft()
                    if self.state[job.file].failed:  # a cell of the file failed already
                        continue
                    job.attempts += 1
                    running[backend.submit(self.context_path, job)] = job
                if not running:
                    continue
                broken = False
                for fut in backend.wait(list(running)):
                    broken |= self._collect(backend, fut, running.pop(fut))
                if broken:  # the local pool lost a process: every task in flight is lost
                    for fut in backend.wait_all(list(running)):
                        self._collect(backend, fut, running.pop(fut))
                    backend.reset()
        finally:
            backend.cancel(list(running))

    def _collect(self, backend: _Backend, fut: Any, job: _Job) -> bool:
        """Handles one finished task; True when it found the local pool broken."""
        try:
            value = backend.result(fut)
        except BrokenProcessPool:
            self._retry_or_fail(job, "the worker process died while running it (killed, or "
                                "out of memory?)", "")
            return True
        except Exception as exc:  # noqa: BLE001 - every task error is reported
            self._retry_or_fail(job, _describe(exc), backend.traceback(fut, exc),
                                retried=backend.retries_tasks)
            return False
        if "repeats" in value:  # an error about the data: a retry would give it again
            self._retry_or_fail(job, value["repeats"], value["traceback"], final=True)
        else:
            self._succeeded(job, value)
        return False

    def _retry_or_fail(self, job: _Job, error: str, trace: str, retried: bool = False,
                       final: bool = False) -> None:
        """Queues the job again, or records its file as failed: when `final`, or when the
        backend (`retried`) or this loop has spent the retries."""
        if not (retried or final) and job.attempts <= self.retries:
            self.queue.append(job)
            return
        attempts = job.attempts if final or not retried else self.retries + 1
        state = self.state[job.file]
        if state.failed:
            return
        state.failed = True
        where = f"cell {job.part}: " if job.kind == "part" else ""
        path = Path(self.files[job.file]["path"])
        if _remove_earlier_output(Path(self.context["output_dir"]), path.name):
            error += " (the output of an earlier run, made with other inputs or options, was "
            error += "removed)"
        self.failed[str(path)] = TileFailure(path, where + error, attempts, trace)
        self._report()

    def _succeeded(self, job: _Job, value: dict[str, Any]) -> None:
        state = self.state[job.file]
        f = self.files[job.file]
        if job.kind == "part":
            state.parts_left.discard(job.part)
            state.part_results.append(value)
            if not state.parts_left and not state.failed:
                self.queue.append(_Job("finalize", job.file))
            return
        parts = state.part_results
        self.done.append(TileResult(
            input=Path(f["path"]), output=Path(value["output"]), points=f["points"],
            seconds=value["seconds"] + sum(p["seconds"] for p in parts),
            worker=value["worker"],
            model_loads=max([value["model_loads"]] + [p["model_loads"] for p in parts]),
            widened=value["widened"] + sum(p["widened"] for p in parts),
            files_read=max([value["files_read"]] + [p["files_read"] for p in parts]),
            cells=1 if state.cells is None else state.cells[0] * state.cells[1],
        ))
        self._report()


class _Backend:
    """Runs jobs: on a Dask cluster, or on a local process pool."""

    capacity: float
    retries_tasks: bool  # whether the backend retried failed tasks itself

    def __enter__(self) -> _Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def submit(self, context_path: str, job: _Job) -> Any:
        raise NotImplementedError

    def wait(self, futures: list[Any]) -> list[Any]:
        raise NotImplementedError

    def wait_all(self, futures: list[Any]) -> list[Any]:
        raise NotImplementedError

    def result(self, fut: Any) -> dict[str, Any]:
        return fut.result()

    def traceback(self, fut: Any, exc: BaseException) -> str:
        return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))

    def reset(self) -> None:
        """Replaces a broken pool (local pool only)."""

    def cancel(self, futures: list[Any]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _DaskBackend(_Backend):
    capacity = math.inf
    retries_tasks = True

    def __init__(self, scheduler: Any, retries: int) -> None:
        import distributed

        self.distributed = distributed
        self.own = not isinstance(scheduler, distributed.Client)
        if self.own:
            try:
                self.client = distributed.Client(scheduler)
            except (OSError, ValueError, TypeError) as exc:  # TimeoutError is an OSError
                raise InputError(f"cannot connect to the Dask scheduler {scheduler!r}: "
                                 f"{_describe(exc)}") from exc
        else:
            self.client = scheduler
        self.retries = retries
        self.run_id = uuid.uuid4().hex[:8]
        self.count = 0

    def submit(self, context_path: str, job: _Job) -> Any:
        self.count += 1
        key = f"hsurf-{job.kind}-{job.file}-{job.part}-{self.run_id}-{self.count}"
        return self.client.submit(_run_job, context_path, job.kind, job.file, job.part,
                                  key=key, retries=self.retries, pure=False)

    def wait(self, futures: list[Any]) -> list[Any]:
        return list(self.distributed.wait(futures, return_when="FIRST_COMPLETED").done)

    def wait_all(self, futures: list[Any]) -> list[Any]:
        return list(self.distributed.wait(futures).done)

    def traceback(self, fut: Any, exc: BaseException) -> str:
        try:
            return "".join(traceback.format_tb(fut.traceback()))
        except Exception:  # noqa: BLE001 - a lost traceback is not an error
            return ""

    def cancel(self, futures: list[Any]) -> None:
        if futures:
            self.client.cancel(futures)

    def close(self) -> None:
        if self.own:
            self.client.close()


class _PoolBackend(_Backend):
    retries_tasks = False

    def __init__(self, workers: int) -> None:
        self.capacity = workers  # no queue in the pool: everything submitted is running
        self.pool = self._new()

    def _new(self) -> ProcessPoolExecutor:
        # spawn: the client may already run ONNX Runtime threads, which fork would copy badly
        return ProcessPoolExecutor(max_workers=int(self.capacity),
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_exit_with_parent, initargs=(os.getpid(),))

    def submit(self, context_path: str, job: _Job) -> Any:
        return self.pool.submit(_run_job, context_path, job.kind, job.file, job.part)

    def wait(self, futures: list[Any]) -> list[Any]:
        return list(wait_futures(futures, return_when=FIRST_COMPLETED).done)

    def wait_all(self, futures: list[Any]) -> list[Any]:
        return list(wait_futures(futures).done)

    def reset(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.pool = self._new()

    def cancel(self, futures: list[Any]) -> None:
        for fut in futures:
            fut.cancel()

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None:  # Ctrl-C, SIGTERM or an error: stop the running tasks now
            self._stop_processes()
        self.close()

    def _stop_processes(self) -> None:
        """Terminates the pool's processes, so that closing does not wait for their tasks
        (their outputs are atomic: a task stopped midway leaves only temporaries, which the
        run removes)."""
        if hasattr(self.pool, "terminate_workers"):  # Python >= 3.14
            self.pool.terminate_workers()
            return
        for process in list((getattr(self.pool, "_processes", None) or {}).values()):
            if process.is_alive():
                process.terminate()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _exit_with_parent(parent: int) -> None:
    """Run in each pool worker: ends it within a second of its client's death (a killed
    client cannot stop its workers, which would otherwise wait for tasks forever)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="hsurf-parent-watch", daemon=True).start()


def _backend(scheduler: Any, workers: int | None, threads: int, retries: int) -> _Backend:
    if scheduler is not None:
        return _DaskBackend(scheduler, retries)
    if workers is None:
        try:
            cpus = len(os.sched_getaffinity(0))
        except AttributeError:
            cpus = os.cpu_count() or 1
        workers = max(1, cpus // threads)
    return _PoolBackend(workers)


# ---------------------------------------------------------------------------------------------
# Worker: per-process caches


_LOCK = threading.Lock()
_ENGINES: dict[tuple, Engine] = {}
_LOADS: dict[tuple, int] = {}
_CONTEXTS: dict[str, dict[str, Any]] = {}


def _context(path: str) -> dict[str, Any]:
    """The run context (read once per process and run)."""
    with _LOCK:
        if path not in _CONTEXTS:
            data = _read_json(Path(path))
            if data is None:
                raise PointCloudFileError(f"{path}: the run's context file is missing or "
                                          "unreadable (is the output folder shared?)")
            while len(_CONTEXTS) >= _ENGINE_CACHE_SIZE:
                _CONTEXTS.pop(next(iter(_CONTEXTS)))
            _CONTEXTS[path] = data
        return _CONTEXTS[path]


def _engine(context: dict[str, Any]) -> tuple[Engine, int]:
    """This process's Engine for the run's model and options, and how often it was loaded."""
    from .models import default_model_path

    model, options = context["model"], context["engine"]
    coverage = int(options.get("fast_coverage", 2))
    smoothing = int(options.get("fast_smoothing", 0))
    smoothing_min = int(options.get("fast_smoothing_min", 0))
    key = (model["sha256"], options["threads"], options["memory_budget_mb"], options["mode"],
           coverage, smoothing, smoothing_min)
    with _LOCK:
        if key not in _ENGINES:
            path = Path(model["path"]) if model["path"] else default_model_path()
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise ModelError(f"{path}: the worker cannot read the model: {exc}") from exc
            if hashlib.sha256(data).hexdigest() != model["sha256"]:
                raise ModelError(f"{path}: this worker's model differs from the client's "
                                 f"(SHA-256 {model['sha256'][:12]}...)")
            while len(_ENGINES) >= _ENGINE_CACHE_SIZE:
                _ENGINES.pop(next(iter(_ENGINES)))
            _ENGINES[key] = Engine(data, threads=options["threads"],
                                   memory_budget_mb=options["memory_budget_mb"],
                                   mode=options["mode"], fast_coverage=coverage,
                                   fast_smoothing=smoothing,
                                   fast_smoothing_min=smoothing_min)
            _LOADS[key] = _LOADS.get(key, 0) + 1
        return _ENGINES[key], _LOADS[key]


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


# ---------------------------------------------------------------------------------------------
# Worker: one task


class _BeyondGatheredError(Exception):
    """A (6,) region reaches `excess` beyond the points a task gathered."""

    def __init__(self, region: np.ndarray, excess: float) -> None:
        super().__init__(excess)
        self.region, self.excess = region, excess


class _TaskRunner(scene._Runner):
    """scene's runner, refusing regions that reach beyond the gathered box (x0, y0, x1, y1)."""

    def __init__(self, *args: Any, gathered: np.ndarray, boxes: np.ndarray) -> None:
        super().__init__(*args)
        self.gathered, self.boxes = gathered, boxes

    def _region_pieces(self, region: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        excess = _excess(region, self.gathered, self.boxes)
        if excess > 0:
            raise _BeyondGatheredError(region, excess)
        return super()._region_pieces(region)


def _excess(region: np.ndarray, gathered: np.ndarray, boxes: np.ndarray) -> float:
    """How far the part of `region` inside some file's box lies outside the gathered box."""
    b = boxes
    hit = ((b[:, 0] <= region[3]) & (b[:, 3] >= region[0]) & (b[:, 1] <= region[4])
           & (b[:, 4] >= region[1]) & (b[:, 2] <= region[5]) & (b[:, 5] >= region[2]))
    if not hit.any():
        return 0.0
    b = b[hit]
    lo = np.maximum(b[:, :2], region[:2])
    hi = np.minimum(b[:, 3:5], region[3:5])
    out = np.concatenate([gathered[:2] - lo, hi - gathered[2:]], axis=1)
    return float(max(out.max(), 0.0))


@dataclass
class _Unit:
    """What one task computes: the core points of one file (or of one cell of it)."""

    context: dict[str, Any]
    file: int
    part: int | None

    def __post_init__(self) -> None:
        self.files = self.context["files"]
        self.info = self.files[self.file]
        self.n = int(self.info["points"])
        self.offset = int(self.info["offset"])
        box = np.asarray(self.info["box"], dtype=np.float64)
        self.file_box = box
        self.core_box = box[[0, 1, 3, 4]].copy()
        self.cells = _cells(self.info, self.context["split_points"])
        if (self.part is None) != (self.cells is None):
            raise InputError(f"{self.info['path']}: task and cell grid disagree")
        if self.cells is not None:
            self._cut(self.cells)
        scene_files = [self.file] if self.context["independent"] else range(len(self.files))
        self.scene_files = [i for i in scene_files if self.files[i]["points"]]
        self.boxes = np.array([self.files[i]["box"] for i in self.scene_files]).reshape(-1, 6)
        if len(self.boxes) == 0:
            self.boxes = box.reshape(1, 6)
        self.bbox = np.concatenate([self.boxes[:, :3].min(axis=0), self.boxes[:, 3:].max(axis=0)])

    def _cut(self, cells: list[int]) -> None:
        gx, gy = cells
        x0, y0, x1, y1 = self.file_box[[0, 1, 3, 4]]
        self.cell_size = np.array([(x1 - x0) / gx, (y1 - y0) / gy])
        ix, iy = divmod(int(self.part), gy)
        lo = np.array([x0, y0]) + np.array([ix, iy]) * self.cell_size
        self.core_box = np.concatenate([lo, lo + self.cell_size])

    def is_core(self, xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Whether each gathered point belongs to this task's core."""
        local = idx - self.offset
        core = (local >= 0) & (local < self.n)
        if self.part is not None and core.any():
            gx, gy = self.cells
            origin = self.file_box[:2]
            ix = np.clip(np.floor((xyz[:, 0] - origin[0]) / self.cell_size[0]), 0, gx - 1)
            iy = np.clip(np.floor((xyz[:, 1] - origin[1]) / self.cell_size[1]), 0, gy - 1)
            core &= (ix.astype(np.int64) * gy + iy.astype(np.int64)) == self.part
        return core


class _CoreSink:
    """Normals by the file's point index into an (n, 3) float32 file, and a done flag each."""

    def __init__(self, normals: Path, flags: Path, offset: int, n: int, block: int) -> None:
        self.normals = scene._FileSink(normals, n, block)
        self.flags, self.offset, self.n = flags, offset, n

    def __call__(self, idx: np.ndarray, normals: np.ndarray) -> None:
        local = idx - self.offset
        self.normals(local, normals)
        mm = np.memmap(self.flags, dtype=np.uint8, mode="r+", shape=(self.n,))
        mm[local] = 1
        mm.flush()
        del mm

    def done(self, local: np.ndarray) -> np.ndarray:
        mm = np.memmap(self.flags, dtype=np.uint8, mode="r", shape=(self.n,))
        out = mm[local] != 0
        del mm
        return out


def _run_job(context_path: str, kind: str, file: int, part: int | None) -> dict[str, Any]:
    """Task: runs one job. An error that a retry would repeat (see :func:`_repeats`) is
    returned as ``{"repeats": error, "traceback": text}``, so neither Dask nor the pool
    retries it."""
    try:
        if kind == "finalize":
            return _run_finalize(context_path, file)
        return _run_unit(context_path, file, part)
    except (InputError, PointCloudFileError) as exc:
        if not _repeats(exc):
            raise
        return {"repeats": _describe(exc), "traceback": traceback.format_exc()}


def _repeats(exc: BaseException) -> bool:
    """Whether an error is about the data itself (a damaged file, points that cannot be
    processed), so that running the task again gives it again. One caused by an ``OSError``
    (a lost mount, a full disk) may pass, and is retried."""
    cause = exc.__cause__ or exc.__context__
    while cause is not None:
        if isinstance(cause, OSError) and not isinstance(cause, PointCloudFileError):
            return False
        cause = cause.__cause__ or cause.__context__
    return isinstance(exc, (InputError, PointCloudFileError))


def _run_unit(context_path: str, file: int, part: int | None) -> dict[str, Any]:
    """Task: normals of one file (written as its output) or of one cell (a part file)."""
    start = time.perf_counter()
    context = _context(context_path)
    engine, loads = _engine(context)
    unit = _Unit(context, file, part)
    out = Path(context["output_dir"])
    name = Path(unit.info["path"]).name
    cells = unit.cells
    work = _task_folder(context, name)
    try:
        solved = _solve(unit, engine, work)
        fingerprint = (_fingerprint(context, unit.info, cells) if part is None
                       else _part_fingerprint(context, unit.info, cells))
        record = dict(fingerprint, regions=[[float(v) for v in solved["region"]]],
                      read=solved["read"], worker=_worker_name(), seconds=0.0)
        laspy = scene._import_laspy()
        if part is None:
            if solved["core"] != unit.n or _count_flags(work / "flags.u8") != unit.n:
                raise InputError(f"{name}: not every point got a normal")
            dst = out / name
            scene._write_las(laspy, Path(unit.info["path"]), dst, work / "normals.f32", unit.n,
                             solved["chunk_points"], _facing(context))
            record.update(output_size=dst.stat().st_size,
                          seconds=time.perf_counter() - start)
            _write_json(_done_path(out, name), record)
        else:
            folder = _parts_folder(out, name)
            folder.mkdir(parents=True, exist_ok=True)
            count = _write_part(folder / f"{part}.bin", work, unit, solved["block"])
            if count != solved["core"]:
                raise InputError(f"cell {part}: {count} of {solved['core']} points done")
            record.update(part=part, core_points=count, seconds=time.perf_counter() - start)
            _write_json(folder / f"{part}.json", record)
        return {"output": str(out / name), "seconds": time.perf_counter() - start,
                "worker": _worker_name(), "model_loads": loads, "widened": solved["widened"],
                "files_read": len(solved["read"])}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _facing(context: dict[str, Any]) -> scene.Facing | None:
    """How the run orients its outputs: upwards, towards its fixed viewpoint or its
    Trajectory (read once per process), or None."""
    if context["options"].get("up"):
        return scene.Facing.of("up", None)
    path = context.get("trajectory")
    if path is not None:
        if path not in _TRAJECTORIES:
            table = np.load(path)
            _TRAJECTORIES.clear()
            _TRAJECTORIES[path] = Trajectory(table[:, 0], table[:, 1:])
        return scene.Facing.of("viewpoint", _TRAJECTORIES[path])
    vp = context["options"]["viewpoint"]
    return scene.Facing.of("viewpoint", None if vp is None else np.asarray(vp, np.float64))


_TRAJECTORIES: dict[str, Trajectory] = {}


def _budget(context: dict[str, Any], engine: Engine, files: list[dict[str, Any]]
            ) -> tuple[int, int, int]:
    """(chunk points, cloud limit, block bytes) within the task's budget, as process_las."""
    budget = context["memory_budget_mb"] * 2**20
    chunk_points, chunk_bytes = scene.io_chunks(budget, max(f["record"] for f in files))
    limit = scene._cloud_limit(engine, budget - chunk_bytes)
    return chunk_points, limit, scene._block_bytes(budget)


def _solve(unit: _Unit, engine: Engine, work: Path) -> dict[str, Any]:
    """Normals of the unit's core points into ``work/normals.f32`` (widening as needed)."""
    files = unit.files
    chunk_points, limit, block = _budget(unit.context, engine, files)
    p = engine.patch_size
    normals, flags = work / "normals.f32", work / "flags.u8"
    for path in (normals, flags):
        with open(path, "wb") as f:
            f.truncate(unit.n * (12 if path == normals else 1))  # sparse until written
    sink = _CoreSink(normals, flags, unit.offset, unit.n, block)
    # The first halo: twice scene.py's initial halo, from the header's mean density.
    core = unit.core_box
    area = float(np.prod(np.maximum(core[2:] - core[:2], 0.0)))
    share = unit.n if unit.cells is None else unit.n / (unit.cells[0] * unit.cells[1])
    spacing = math.sqrt(area / max(share, 1.0))
    if not spacing > 0:
        spacing = max(float((core[2:] - core[:2]).max()), 1.0) * 1e-3
    margin = 2 * scene._HALO_FACTOR * spacing * math.sqrt(p / math.pi)
    gathered = np.concatenate([core[:2] - margin, core[2:] + margin])
    widened = 0
    while True:
        local = _gather(unit, gathered, work / "tiles", chunk_points, block, limit)
        if local["source"] is None:  # no core points (an empty file or cell)
            break
        try:
            runner = _TaskRunner(engine, local["source"], local["tiling"], unit.bbox, limit,
                                 block, sink, None, unit.n, gathered=gathered,
                                 boxes=unit.boxes)
            deferred = _run_core(runner, local["tiling"], local["source"], unit, sink, limit)
        finally:
            local["source"].remove()
        if not deferred:
            break
        # Gather again over a box that holds every region that reached out, each reaching
        # out twice as far (the retries of scene's rule may widen them further).
        widened += 1
        lo, hi = gathered[:2].copy(), gathered[2:].copy()
        for region, excess in deferred:
            lo = np.minimum(lo, np.maximum(region[:2], unit.bbox[:2]) - excess)
            hi = np.maximum(hi, np.minimum(region[3:5], unit.bbox[3:5]) + excess)
        gathered = np.concatenate([lo, hi])
    return {"region": gathered, "read": local["read"], "core": local["core"],
            "widened": widened, "chunk_points": chunk_points, "block": block}


def _count_flags(path: Path) -> int:
    total = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            total += int(np.count_nonzero(np.frombuffer(block, dtype=np.uint8)))
    return total


def _gather(unit: _Unit, box: np.ndarray, folder: Path, chunk_points: int, block: int,
            limit: int) -> dict[str, Any]:
    """Spills the scene's points inside the (x, y) `box` (and the unit's core) into per-tile
    files of a fresh :class:`scene._Tiling`; checks counts and header bounds of files read."""
    laspy = scene._import_laspy()
    facing = _facing(unit.context)
    trajectory = None if facing is None else facing.trajectory
    span = TimeSpan(unit.info["path"])  # of the core points' gps_time
    folder.mkdir(exist_ok=True)
    spill = folder / "gathered.bin"
    read: dict[str, list[int]] = {}
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    count = core = 0
    with open(spill, "wb") as out:
        for i in unit.scene_files:
            f = unit.files[i]
            b = np.asarray(f["box"])
            if i != unit.file and not _meets(b, box):
                continue
            path = Path(f["path"])
            if _stat(path) != f["stat"]:
                raise PointCloudFileError(f"{path}: the file changed during the run")
            read[str(path)] = f["stat"]
            done = 0
            try:
                for chunk in scene._chunks(laspy, path, chunk_points):
                    xyz = np.stack([np.asarray(chunk.x), np.asarray(chunk.y),
                                    np.asarray(chunk.z)], axis=1)
                    idx = np.arange(f["offset"] + done, f["offset"] + done + len(xyz),
                                    dtype=np.int64)
                    done += len(xyz)
                    if not (np.all(xyz >= b[:3]) and np.all(xyz <= b[3:])):
                        raise PointCloudFileError(
                            f"{path}: points lie outside the header's bounds; rewrite the "
                            "header (e.g. with laspy or PDAL) so that the tiles' halos can be "
                            "found")
                    keep = ((xyz[:, 0] >= box[0]) & (xyz[:, 0] <= box[2])
                            & (xyz[:, 1] >= box[1]) & (xyz[:, 1] <= box[3]))
                    if i == unit.file:
                        is_core = unit.is_core(xyz, idx)
                        core += int(is_core.sum())
                        keep |= is_core
                        if trajectory is not None:
                            span.add(np.asarray(chunk.gps_time)[is_core])
                    if keep.any():
                        records = np.empty(int(keep.sum()), dtype=scene._RECORD)
                        records["xyz"], records["idx"] = xyz[keep], idx[keep]
                        records.tofile(out)
                        lo = np.minimum(lo, records["xyz"].min(axis=0))
                        hi = np.maximum(hi, records["xyz"].max(axis=0))
                        count += len(records)
                if done != f["points"]:
                    raise PointCloudFileError(f"{path}: the header says {f['points']} points, "
                                              f"the file holds {done}")
                if i == unit.file and trajectory is not None:
                    trajectory.check_span(span)  # before any estimation, not at the end
            except (PointCloudFileError, *las_io.read_errors(laspy)) as exc:
                if i == unit.file:
                    raise
                # Without this neighbour the halo is not exact: the tile fails, naming it.
                raise PointCloudFileError(
                    "a neighbouring file that this tile's halo needs cannot be read: "
                    f"{_describe(exc)} (fix that file, or run with --independent)") from exc

    def pieces() -> Iterator[np.ndarray]:
        with open(spill, "rb") as f:
            while True:
                part = np.fromfile(f, dtype=scene._RECORD, count=chunk_points)
                if part.size == 0:
                    return
                yield part

    result = {"source": None, "tiling": None, "read": read, "core": core, "points": count}
    if core:
        tiling = scene._Tiling.build(np.concatenate([lo, hi]), count,
                                     lambda: (r["xyz"][:, :2] for r in pieces()), limit // 2,
                                     None)
        source = scene._FileSource(folder, tiling, block)
        for records in pieces():
            source.add(records["xyz"], records["idx"])
        result.update(source=source, tiling=tiling)
    spill.unlink()
    return result


def _run_core(runner: _TaskRunner, tiling: Any, source: Any, unit: _Unit, sink: _CoreSink,
              limit: int) -> list[tuple[np.ndarray, float]]:
    """scene's per-tile loop (halo and voxel from each tile's spacing) over core points not yet
    estimated. Queries whose regions reach beyond the gathered points are left for a wider
    gathering: returns those regions and how far each reached out."""
    p = runner.p
    deferred: list[tuple[np.ndarray, float]] = []

    def solve(xs: list[np.ndarray], ids: list[np.ndarray], halo: float) -> None:
        try:
            runner._solve(np.concatenate(xs), np.concatenate(ids), halo, False)
        except _BeyondGatheredError as need:  # its points not estimated yet stay undone
            deferred.append((need.region, need.excess))

    for t in range(len(tiling)):
        spacing = tiling.spacing[t]
        halo = scene._HALO_FACTOR * spacing * math.sqrt(p / math.pi)
        runner.voxel = scene._VOXEL_FACTOR * spacing * math.sqrt(p)
        xs, ids, held = [], [], 0
        for xyz, idx in source.pieces(t):
            keep = unit.is_core(xyz, idx)
            if keep.any():
                keep[keep] = ~sink.done(idx[keep] - unit.offset)
            if not keep.any():
                continue
            xs.append(xyz[keep])
            ids.append(idx[keep])
            held += int(keep.sum())
            if held >= limit // 2:
                solve(xs, ids, halo)
                xs, ids, held = [], [], 0
        if held:
            solve(xs, ids, halo)
    return deferred


def _write_part(path: Path, work: Path, unit: _Unit, block: int) -> int:
    """Writes the core points' (index, normal) records atomically; returns their count."""
    step = max(4096, block // 16)
    count = 0
    with atomic_output(path) as tmp, open(tmp, "wb") as out:
        flags = np.memmap(work / "flags.u8", dtype=np.uint8, mode="r", shape=(unit.n,)) \
            if unit.n else np.zeros(0, dtype=np.uint8)
        normals = np.memmap(work / "normals.f32", dtype=np.float32, mode="r",
                            shape=(unit.n, 3)) if unit.n else np.zeros((0, 3), np.float32)
        for s in range(0, unit.n, step):
            local = np.flatnonzero(flags[s:s + step]) + s
            if local.size:
                records = np.empty(local.size, dtype=_PART)
                records["idx"], records["normal"] = local, normals[local]
                records.tofile(out)
                count += local.size
        del flags, normals
    return count


def _run_finalize(context_path: str, file: int) -> dict[str, Any]:
    """Task: a split file's output from its cells' results; removes the cells' files."""
    start = time.perf_counter()
    context = _context(context_path)
    f = context["files"][file]
    n = int(f["points"])
    out = Path(context["output_dir"])
    name = Path(f["path"]).name
    cells = _cells(f, context["split_points"])
    folder = _parts_folder(out, name)
    work = _task_folder(context, name)
    budget = context["memory_budget_mb"] * 2**20
    block = scene._block_bytes(budget)
    chunk_points = int(np.clip(min(64 * 2**20, budget / 8) // (2 * f["record"] + 128),
                               10_000, 1_000_000))
    try:
        normals = work / "normals.f32"
        with open(normals, "wb") as h:
            h.truncate(n * 12)
        sink = scene._FileSink(normals, n, block)
        total = 0
        read: dict[str, list[int]] = {}
        regions = []
        for k in range(cells[0] * cells[1]):
            record = _read_json(folder / f"{k}.json")
            if record is None:
                raise PointCloudFileError(f"{folder / f'{k}.json'}: a cell's record is missing")
            read.update(record["read"])
            regions.extend(record["regions"])
            with open(folder / f"{k}.bin", "rb") as h:
                while True:
                    part = np.fromfile(h, dtype=_PART, count=max(4096, block // 64))
                    if part.size == 0:
                        break
                    sink(part["idx"], part["normal"])
                    total += part.size
        if total != n:
            raise PointCloudFileError(f"{name}: the cells hold {total} of {n} points")
        laspy = scene._import_laspy()
        dst = out / name
        scene._write_las(laspy, Path(f["path"]), dst, normals, n, chunk_points,
                         _facing(context))
        record = dict(_fingerprint(context, f, cells), regions=regions, read=read,
                      worker=_worker_name(), output_size=dst.stat().st_size,
                      seconds=time.perf_counter() - start)
        _write_json(_done_path(out, name), record)
        shutil.rmtree(folder, ignore_errors=True)
        return {"output": str(dst), "seconds": time.perf_counter() - start,
                "worker": _worker_name(), "model_loads": 0, "widened": 0,
                "files_read": len(read)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
