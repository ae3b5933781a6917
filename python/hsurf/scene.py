"""Large scenes: normals computed tile by tile, exactly, in memory or out of core (LAS/LAZ).

A scene is cut into rectangular tiles in (x, y). Each tile's points are estimated inside a
cloud made of the tile plus a halo of neighbouring points, and every result is checked:

**Exactness rule.** A point's patch is its P nearest neighbours (P = ``engine.patch_size``,
the point itself included). Let R be the region a tile's cloud was gathered from (the tile's
points' bounding box widened by the halo width h in x and y, unbounded in z; on a retry a box
widened in x, y and z) and let r_P(q) be the distance from a core point q to its P-th
neighbour among the points inside R. If ``r_P(q) <= d(q, boundary of R)``, every point
outside R is farther from q than r_P(q), so q's P nearest neighbours in the whole scene are
exactly those found in R: q's normal is the one an in-memory run computes. Points that fail
the test (a small margin for float rounding included) are not estimated; they are gathered
again with a wider region (margin 1.05 r_P(q), which is sure to pass, since r_P can only
shrink as R grows) until all pass. The result is therefore exact, not approximate: tiled and
untiled runs differ only by float32 rounding of each cloud's local coordinates (hsurf
re-centres every cloud on its own float64 origin), which can also resolve exact distance
ties differently. Clouds keep the points of R in original-index order, so kNN ties break as
in the untiled run.

Memory: no cloud holds more points than the budget allows. A region that would (a cluster
denser than a tile can be cut, a sparse outlier whose neighbours are far) is narrowed to
what fits, or its queries are split in two, and a single query left over gets its P nearest
by streaming the region's points in pieces; the same rule then decides exactness. An upper
bound of r_P from voxel counts spares the kNN check for points far from the region's edge.

:func:`estimate_tiled` runs this on an in-memory array; :func:`process_las` on LAS/LAZ files
larger than memory, reading and writing them in chunks.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ._validation import as_points, check_memory_budget, is_int, viewpoint_for
from .cloud import Cloud
from .engine import DEFAULT_MEMORY_BUDGET_MB, Engine
from .errors import InputError, PointCloudFileError
from .io import las as las_io
from .io.atomic import atomic_output, check_destination, temporary_prefix
from .trajectory import TimeSpan, Trajectory

__all__ = ["NORMAL_DIMENSIONS", "SceneSummary", "estimate_tiled", "process_las"]

#: Extra dimensions added to LAS/LAZ output (PDAL's names), float32.
NORMAL_DIMENSIONS = ("NormalX", "NormalY", "NormalZ")

#: Working memory per point of a tile's cloud: float64 coordinates and indices as gathered,
#: the sorted copies, the native float32 copy and KD-tree, results. Measured, then rounded up.
TILE_BYTES_PER_POINT = 200

#: Memory per point of ``orient="mst"``, which runs on the whole scene at once (707 bytes
#: measured at 1M points, rounded up).
MST_BYTES_PER_POINT = 768

_RECORD = np.dtype([("xyz", "<f8", (3,)), ("idx", "<i8")])  # a spilled point
_PIECE = 1 << 18  # points per block of in-memory work (bounds float64 temporaries)
_BLOCK_SHARE = 16  # one read, kNN or write block uses at most budget / _BLOCK_SHARE bytes
_MAX_CELLS = 1 << 20  # cells of the density grid the tiles are cut from
_HALO_FACTOR = 2.5  # initial halo: this many times the estimated r_P
_RETRY_MARGIN = 1.05
_VOXEL_FACTOR = 0.5  # voxel side for the r_P bound, times spacing * sqrt(P)


@dataclass(frozen=True)
class SceneSummary:
    """What a tiled run did: points, tiles, retries with a wider region (a point counted per
    retry), seconds."""

    points: int
    tiles: int
    recomputed: int
    seconds: float


# ---------------------------------------------------------------------------------------------
# Public API


def estimate_tiled(
    engine: Engine,
    points: object,
    tile_size: float | None = None,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Normals of an in-memory cloud computed tile by tile; equal to ``engine.estimate(points)``
    in per-point mode, close to it in fast mode (each tile chooses its own seeds).

    Args:
        engine: the :class:`~hsurf.Engine` to run.
        points: (N, 3) coordinates (any real dtype; kept float64), N >= ``engine.patch_size``.
        tile_size: side of the square (x, y) tiles in the points' units; None cuts tiles from
            the point density so that one tile's cloud fits `memory_budget_mb`.
        memory_budget_mb: memory for one tile's working set (MiB), the engine's batch included.
            The (N, 3) input and the (N, 3) float32 result are not counted.
        progress: optional ``progress(done, total)`` after each tile.
    Returns:
        (N, 3) float32 unit normals (NaN rows as in :meth:`Engine.estimate`). See the module
        docstring for the exactness rule.
    """
    budget = check_memory_budget(memory_budget_mb) * 2**20
    _check_tile_size(tile_size)
    pts = as_points(points)
    if pts.dtype != np.float64:
        pts = pts.astype(np.float64)
    n = len(pts)
    out = np.full((n, 3), np.nan, dtype=np.float32)
    if n == 0:
        return out
    _check_count(engine, n)
    limit = _cloud_limit(engine, budget, strict=False)
    block = _block_bytes(budget)
    bbox = np.concatenate([pts.min(axis=0), pts.max(axis=0)])
    tiling = _Tiling.build(
        bbox, n, lambda: ((pts[s:s + _PIECE, :2]) for s in range(0, n, _PIECE)),
        limit // 2, tile_size,
    )
    source = _MemorySource(pts, tiling, block)

    def sink(idx: np.ndarray, normals: np.ndarray) -> None:
        out[idx] = normals

    _Runner(engine, source, tiling, bbox, limit, block, sink, progress, n).run()
    return out


def process_las(
    input_path: str | os.PathLike[str],
    output_path: str | os.PathLike[str],
    engine: Engine,
    memory_budget_mb: float = 1024,
    orient: str | None = None,
    viewpoint: object = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    tile_size: float | None = None,
    chunk_points: int | None = None,
) -> SceneSummary:
    """Normals of a LAS/LAZ file of any size, written as a LAS/LAZ copy with normals added.

    The input is read in chunks (twice: once to spill coordinates into spatial tiles in a
    temporary folder beside the output, once to copy every point to the output); tiles are
    processed with exact halos (module docstring), normals kept on disk by original index.
    The output keeps every original dimension, value, scale, offset and VLR, and adds float32
    extra dimensions ``NormalX``, ``NormalY``, ``NormalZ`` (PDAL's names; existing ones are
    overwritten). Coordinates are used as laspy scales them (float64), so survey offsets keep
    full precision. The output is written atomically: on any failure or Ctrl-C neither a
    partial output nor temporary files remain.

    Args:
        input_path: ``.las`` or ``.laz`` file.
        output_path: ``.las`` or ``.laz`` (compressed) output; its folder must exist.
        engine: the :class:`~hsurf.Engine`; its batch memory (``batch_size`` times the model's
            ``hsurf.bytes_per_patch``) counts against the budget, so build it with a
            ``memory_budget_mb`` of at most a quarter of this one.
        memory_budget_mb: peak working memory (MiB) beyond the interpreter and libraries,
            whatever the number of points (except ``orient="mst"``, see below).
        orient: None (normals as estimated), ``"viewpoint"`` (each normal faces `viewpoint`,
            default the origin, in file coordinates), ``"up"`` (n_z >= 0) or ``"mst"`` (see
            :func:`hsurf.orient.orient_normals`; it needs the whole scene in memory, about
            0.7 KB per point, and is refused when that exceeds the budget).
        viewpoint: (3,) sensor position for ``orient="viewpoint"``, or a
            :class:`hsurf.Trajectory`: each normal faces where the sensor was at the point's
            ``gps_time`` (the file needs a point format with GPS time, and its times must lie
            within the trajectory's span: checked in the first pass, before any estimation).
        progress: optional ``progress(done, total)``: points whose normal is final.
        tile_size: side of square (x, y) tiles in file units (default: cut from the density).
        chunk_points: points per read/write chunk (default: from the budget).
    Returns:
        A :class:`SceneSummary`.
    Raises:
        PointCloudFileError: unreadable input, unknown output extension, missing output folder.
        InputError: too few points, a budget too small for the engine, bad `orient`.
    """
    laspy = _import_laspy()
    start_time = time.perf_counter()
    src, dst = Path(input_path), Path(output_path)
    if dst.suffix.lower() not in (".las", ".laz"):
        raise PointCloudFileError(f"{dst}: output must be .las or .laz")
    if not src.is_file():
        raise PointCloudFileError(f"{src}: no such file")
    check_destination(dst)
    folder = dst.parent if str(dst.parent) else Path(".")
    las_io.check_laz_backend(dst)
    if orient not in (None, "none", "viewpoint", "mst", "up"):
        raise InputError(f"orient must be None, 'viewpoint', 'mst' or 'up', not {orient!r}")
    vp = viewpoint_for(orient, viewpoint)
    trajectory = vp if isinstance(vp, Trajectory) else None
    facing = Facing.of(orient, vp)

    budget = check_memory_budget(memory_budget_mb) * 2**20
    _check_tile_size(tile_size)
    if chunk_points is not None and (not is_int(chunk_points) or chunk_points < 1):
        raise InputError(f"chunk_points must be a positive integer or None, not {chunk_points!r}")
    header = _read_header(laspy, src)
    n = int(header.point_count)
    if n:
        _check_count(engine, n, src)
    if trajectory is not None and "gps_time" not in header.point_format.dimension_names:
        raise InputError(f"{src}: point format {header.point_format.id} has no gps_time, which "
                         "orienting by a trajectory needs")
    if orient == "mst" and n * MST_BYTES_PER_POINT > budget:
        raise InputError(
            f"orient='mst' needs about {n * MST_BYTES_PER_POINT / 2**20:.0f} MiB for {n} points, "
            f"more than the memory budget ({memory_budget_mb} MiB); raise the budget or use "
            "orient='viewpoint'"
        )
    chunk_points, chunk_bytes = io_chunks(budget, int(header.point_format.size), chunk_points)
    limit = _cloud_limit(engine, budget - chunk_bytes)
    block = _block_bytes(budget)

    try:
        work = Path(tempfile.mkdtemp(prefix=temporary_prefix(dst.name), suffix=".hsurf-tiles",
                                     dir=folder))
    except OSError as exc:
        raise PointCloudFileError(f"{dst}: cannot create a folder in {folder}: {exc}") from exc
    try:
        if n == 0:  # an empty file: an empty copy with the normal dimensions
            (work / "normals.f32").touch()
            _write_las(laspy, src, dst, work / "normals.f32", 0, chunk_points, facing)
            return SceneSummary(0, 0, 0, time.perf_counter() - start_time)
        coords = work / "coords.f64"
        # The first pass also checks, before any estimation, what the output will need.
        span = TimeSpan(str(src)) if trajectory is not None else None
        waves = dst.suffix.lower() == ".laz" and header.point_format.id in (9, 10)

        def inspect(chunk: Any) -> None:
            if span is not None:
                span.add(chunk.gps_time)
            if waves:
                las_io.check_laz_waveforms(header.point_format.id, chunk, dst)

        bbox = _spill_coordinates(laspy, src, coords, chunk_points, n, inspect)
        if trajectory is not None:
            trajectory.check_span(span)
        tiling = _Tiling.build(
            bbox, n, lambda: (c[:, :2] for c in _read_coords(coords, n, chunk_points)),
            limit // 2, tile_size,
        )
        source = _FileSource(work, tiling, block)
        done = 0
        for c in _read_coords(coords, n, chunk_points):
            source.add(c, np.arange(done, done + len(c), dtype=np.int64))
            done += len(c)
        coords.unlink()
        normals_file = work / "normals.f32"
        with open(normals_file, "wb") as f:
            f.truncate(n * 12)
        runner = _Runner(engine, source, tiling, bbox, limit, block,
                         _FileSink(normals_file, n, block), progress, n)
        runner.run()
        source.remove()
        if orient == "mst":
            _orient_file_mst(laspy, src, normals_file, n, engine.threads)
        _write_las(laspy, src, dst, normals_file, n, chunk_points, facing)
        return SceneSummary(n, runner.tiles_done, runner.recomputed,
                            time.perf_counter() - start_time)
    except OSError as exc:  # the run's own files (reading src and writing dst say so already)
        if isinstance(exc, PointCloudFileError):
            raise
        raise PointCloudFileError(f"{dst}: the run's temporary files in {folder} could not be "
                                  f"written or read: {exc.strerror or exc} (a full disk?)") from exc
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# Budget


def _engine_batch_bytes(engine: Engine) -> int:
    """Bytes of one engine batch: the model's activations plus patches and results."""
    p = engine.patch_size
    try:
        per_patch = int(engine.metadata.get("hsurf.bytes_per_patch", ""))
    except ValueError:
        per_patch = 0
    if per_patch <= 0:
        per_patch = p * 16384
    return engine.batch_size * (per_patch + p * 3 * 4 * 2 + 64)


def io_chunks(budget_bytes: float, record: int, chunk_points: int | None = None
              ) -> tuple[int, int]:
    """(points, bytes) of one LAS read/write chunk of `record`-byte points within the budget:
    `chunk_points`, or by default an eighth of the budget up to 64 MiB (10k to 1M points).
    InputError when the chunks would leave nothing of the budget."""
    if chunk_points is None:
        io_bytes = min(64 * 2**20, budget_bytes / 8)
        chunk_points = int(np.clip(io_bytes // (2 * record + 128), 10_000, 1_000_000))
    chunk_bytes = int(chunk_points) * (2 * record + 128)
    if chunk_bytes >= budget_bytes:
        raise InputError(
            f"the memory budget ({budget_bytes / 2**20:g} MiB) leaves nothing beside the "
            f"read/write chunks of {chunk_points} points ({chunk_bytes / 2**20:.1f} MiB); "
            "raise memory_budget_mb or lower chunk_points"
        )
    return int(chunk_points), chunk_bytes


def _cloud_limit(engine: Engine, budget_bytes: float, strict: bool = True) -> int:
    """Most points one tile cloud may hold within `budget_bytes`, after the engine's batch.

    With `strict`, a batch over half the budget is an error; otherwise half the budget is
    left to the tile whatever the batch.
    """
    batch = _engine_batch_bytes(engine)
    if not strict:
        batch = min(batch, budget_bytes / 2)
    if batch > budget_bytes / 2:
        raise InputError(
            f"the engine's batch needs {batch / 2**20:.1f} MiB, more than half the memory "
            f"budget ({budget_bytes / 2**20:.1f} MiB available); build the Engine with a "
            "smaller memory_budget_mb (a quarter of this budget) or batch_size"
        )
    limit = int((budget_bytes - batch) // TILE_BYTES_PER_POINT)
    return max(limit, 8 * engine.patch_size)


def _block_bytes(budget_bytes: float) -> int:
    """Bytes for one read, kNN or write block: a small share of the budget, 1 to 256 MiB (a
    larger block reads no faster, and a huge budget must not allocate by itself)."""
    return int(min(max(1 << 20, budget_bytes // _BLOCK_SHARE), 1 << 28))


def _check_count(engine: Engine, n: int, source: Path | None = None) -> None:
    if n < engine.patch_size:
        cloud = f"{source}: the file" if source is not None else "the cloud"
        raise InputError(
            f"{cloud} has {n} points; this model needs at least {engine.patch_size} "
            "(its patch size)"
        )


# ---------------------------------------------------------------------------------------------
# Tiles


@dataclass
class _Tiling:
    """Rectangular (x, y) tiles cut from a density grid of square cells."""

    origin: np.ndarray  # (2,) float64: lower corner of the grid
    cell: float  # cell side
    shape: tuple[int, int]  # cells in x and y
    cell_tile: np.ndarray  # (gx, gy) int32: tile of each cell, -1 for empty cells
    boxes: np.ndarray  # (T, 4) float64: x0, y0, x1, y1 of each tile
    counts: np.ndarray  # (T,) int64 points per tile
    spacing: np.ndarray  # (T,) float64 typical point spacing in each tile's occupied cells

    @classmethod
    def build(
        cls,
        bbox: np.ndarray,
        n: int,
        xy_chunks: Callable[[], Iterator[np.ndarray]],
        max_core: int,
        tile_size: float | None,
    ) -> _Tiling:
        lo = bbox[:2]
        span = np.maximum(bbox[3:5] - lo, 0.0)
        tiny = max(float(span.max()), 1.0) * 1e-9
        span = np.maximum(span, tiny)
        if tile_size is not None:  # checked by the callers, before any work
            cell = float(tile_size)
            if math.ceil(span[0] / cell) * math.ceil(span[1] / cell) > _MAX_CELLS:
                raise InputError(f"tile_size {tile_size} gives more than {_MAX_CELLS} tiles")
        else:
            cells = min(_MAX_CELLS, max(256, 64 * n // max(max_core, 1), n // 1024))
            cell = float(math.sqrt(span[0] * span[1] / cells))
            cell = max(cell, float(span.max()) / 4096, tiny)
        gx = max(1, math.ceil(span[0] / cell))
        gy = max(1, math.ceil(span[1] / cell))
        while gx * gy > _MAX_CELLS:  # a very elongated scene
            cell *= 1.5
            gx, gy = max(1, math.ceil(span[0] / cell)), max(1, math.ceil(span[1] / cell))
        hist = np.zeros(gx * gy, dtype=np.int64)
        for xy in xy_chunks():
            hist += np.bincount(_cell_ids(xy, lo, cell, gx, gy), minlength=gx * gy)
        hist = hist.reshape(gx, gy)
        if tile_size is not None:
            nonempty = np.argwhere(hist > 0)
            leaves = [(i, i + 1, j, j + 1) for i, j in nonempty]
        else:
            leaves = _kd_split(hist, max_core)
        cell_tile = np.full((gx, gy), -1, dtype=np.int32)
        boxes = np.empty((len(leaves), 4))
        counts = np.empty(len(leaves), dtype=np.int64)
        spacing = np.empty(len(leaves))
        for t, (i0, i1, j0, j1) in enumerate(leaves):
            cell_tile[i0:i1, j0:j1] = t
            boxes[t] = (lo[0] + i0 * cell, lo[1] + j0 * cell, lo[0] + i1 * cell, lo[1] + j1 * cell)
            block = hist[i0:i1, j0:j1]
            counts[t] = block.sum()
            spacing[t] = cell * math.sqrt(np.count_nonzero(block) / max(counts[t], 1))
        # Points on the grid's outer edge are clipped into the edge cells: widen edge boxes.
        boxes[:, 0] = np.where(boxes[:, 0] <= lo[0], -np.inf, boxes[:, 0])
        boxes[:, 1] = np.where(boxes[:, 1] <= lo[1], -np.inf, boxes[:, 1])
        boxes[:, 2] = np.where(boxes[:, 2] >= lo[0] + gx * cell, np.inf, boxes[:, 2])
        boxes[:, 3] = np.where(boxes[:, 3] >= lo[1] + gy * cell, np.inf, boxes[:, 3])
        return cls(lo.copy(), cell, (gx, gy), cell_tile, boxes, counts, spacing)

    def __len__(self) -> int:
        return len(self.counts)

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(n,) int32 tile of each (n, 2) point."""
        ids = _cell_ids(xy, self.origin, self.cell, *self.shape)
        return self.cell_tile.ravel()[ids]

    def overlapping(self, region: np.ndarray) -> np.ndarray:
        """Tiles whose (x, y) box meets the closed region (6,) x0, y0, z0, x1, y1, z1."""
        b = self.boxes
        eps = 1e-9 * self.cell  # a point floored into a cell may lie an ulp outside its box
        hit = ((b[:, 0] - eps <= region[3]) & (b[:, 2] + eps >= region[0])
               & (b[:, 1] - eps <= region[4]) & (b[:, 3] + eps >= region[1]))
        return np.flatnonzero(hit)


def _cell_ids(xy: np.ndarray, lo: np.ndarray, cell: float, gx: int, gy: int) -> np.ndarray:
    ix = np.clip(np.floor((xy[:, 0] - lo[0]) / cell), 0, gx - 1).astype(np.int64)
    iy = np.clip(np.floor((xy[:, 1] - lo[1]) / cell), 0, gy - 1).astype(np.int64)
    return ix * gy + iy


def _kd_split(hist: np.ndarray, max_core: int) -> list[tuple[int, int, int, int]]:
    """Splits the grid at count medians until each non-empty block holds <= max_core points."""
    table = np.zeros((hist.shape[0] + 1, hist.shape[1] + 1), dtype=np.int64)
    table[1:, 1:] = hist.cumsum(axis=0).cumsum(axis=1)

    def count(i0: int, i1: int, j0: int, j1: int) -> int:
        return int(table[i1, j1] - table[i0, j1] - table[i1, j0] + table[i0, j0])

    leaves = []
    stack = [(0, hist.shape[0], 0, hist.shape[1])]
    while stack:
        i0, i1, j0, j1 = stack.pop()
        c = count(i0, i1, j0, j1)
        if c == 0:
            continue
        if c <= max_core or (i1 - i0 == 1 and j1 - j0 == 1):
            leaves.append((i0, i1, j0, j1))
            continue
        if i1 - i0 >= j1 - j0:  # cut in x at the median
            cum = (table[i0 + 1:i1 + 1, j1] - table[i0 + 1:i1 + 1, j0]
                   - (table[i0, j1] - table[i0, j0]))
            cut = i0 + int(np.clip(np.searchsorted(cum, c / 2) + 1, 1, i1 - i0 - 1))
            stack += [(i0, cut, j0, j1), (cut, i1, j0, j1)]
        else:
            cum = (table[i1, j0 + 1:j1 + 1] - table[i0, j0 + 1:j1 + 1]
                   - (table[i1, j0] - table[i0, j0]))
            cut = j0 + int(np.clip(np.searchsorted(cum, c / 2) + 1, 1, j1 - j0 - 1))
            stack += [(i0, i1, j0, cut), (i0, i1, cut, j1)]
    leaves.sort()
    return leaves


# ---------------------------------------------------------------------------------------------
# Where tile points come from, and where normals go


class _MemorySource:
    """Tile points of an in-memory (N, 3) float64 array, grouped by tile, index order kept."""

    def __init__(self, points: np.ndarray, tiling: _Tiling, block: int) -> None:
        self.points = points
        self.piece = max(4096, block // 64)
        tile = np.empty(len(points), dtype=np.int32)
        for s in range(0, len(points), _PIECE):
            tile[s:s + _PIECE] = tiling.tile_of(points[s:s + _PIECE, :2])
        self.order = np.argsort(tile, kind="stable")
        self.starts = np.searchsorted(tile[self.order], np.arange(len(tiling) + 1))

    def pieces(self, t: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        ids = self.order[self.starts[t]:self.starts[t + 1]]
        for s in range(0, len(ids), self.piece):
            part = ids[s:s + self.piece]
            yield self.points[part], part


class _FileSource:
    """Tile points spilled to one binary file per tile ((x, y, z) float64, index int64)."""

    def __init__(self, folder: Path, tiling: _Tiling, block: int) -> None:
        self.folder = folder
        self.tiling = tiling
        self.piece = max(4096, block // (2 * _RECORD.itemsize))  # a read and its filtered copy

    def _path(self, t: int) -> Path:
        return self.folder / f"tile{t:06d}.bin"

    def add(self, xyz: np.ndarray, idx: np.ndarray) -> None:
        """Appends points (in increasing index order) to their tiles' files."""
        tile = self.tiling.tile_of(xyz[:, :2])
        order = np.argsort(tile, kind="stable")
        tile = tile[order]
        cuts = np.flatnonzero(np.diff(tile)) + 1
        records = np.empty(len(order), dtype=_RECORD)
        records["xyz"] = xyz[order]
        records["idx"] = idx[order]
        for part in np.split(np.arange(len(order)), cuts):
            if part.size:
                with open(self._path(int(tile[part[0]])), "ab") as f:
                    records[part[0]:part[-1] + 1].tofile(f)

    def pieces(self, t: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        path = self._path(t)
        if not path.exists():
            return
        with open(path, "rb") as f:
            while True:
                part = np.fromfile(f, dtype=_RECORD, count=self.piece)
                if part.size == 0:
                    return
                yield part["xyz"], part["idx"]

    def remove(self) -> None:
        for t in range(len(self.tiling)):
            self._path(t).unlink(missing_ok=True)


class _FileSink:
    """Writes normals by original index into an (N, 3) float32 file, a few pages at a time."""

    def __init__(self, path: Path, n: int, block: int) -> None:
        self.path, self.n = path, n
        self.step = max(256, block // 4096)  # scattered writes: at most one page per point

    def __call__(self, idx: np.ndarray, normals: np.ndarray) -> None:
        order = np.argsort(idx)
        for s in range(0, len(order), self.step):  # mapped pages stay within one block
            part = order[s:s + self.step]
            mm = np.memmap(self.path, dtype=np.float32, mode="r+", shape=(self.n, 3))
            mm[idx[part]] = normals[part]
            mm.flush()
            del mm


# ---------------------------------------------------------------------------------------------
# The tile runner


class _Runner:
    """Estimates every tile's points with exact halos (see the module docstring)."""

    def __init__(self, engine: Engine, source: _MemorySource | _FileSource, tiling: _Tiling,
                 bbox: np.ndarray, limit: int, block: int,
                 sink: Callable[[np.ndarray, np.ndarray], None],
                 progress: Callable[[int, int], None] | None, total: int) -> None:
        self.engine, self.source, self.tiling = engine, source, tiling
        self.bbox, self.limit, self.sink = bbox, limit, sink
        self.knn_step = max(256, block // (12 * engine.patch_size))
        self.progress, self.total = progress, total
        self.p = engine.patch_size
        self.done = 0
        self.recomputed = 0
        self.tiles_done = 0
        self.knn_checked = 0
        self.voxel = 0.0

    def run(self) -> None:
        for t in range(len(self.tiling)):
            spacing = self.tiling.spacing[t]
            halo = _HALO_FACTOR * spacing * math.sqrt(self.p / math.pi)
            self.voxel = _VOXEL_FACTOR * spacing * math.sqrt(self.p)
            # The core is loaded in parts of at most half the cloud limit (overfull tiles).
            xs, ids, held = [], [], 0
            for xyz, idx in self.source.pieces(t):
                xs.append(xyz)
                ids.append(idx)
                held += len(idx)
                if held >= self.limit // 2:
                    self._solve(np.concatenate(xs), np.concatenate(ids), halo, False)
                    xs, ids, held = [], [], 0
            if held:
                self._solve(np.concatenate(xs), np.concatenate(ids), halo, False)
            self.tiles_done += 1

    def _solve(self, qxyz: np.ndarray, qidx: np.ndarray, margin: float, in_z: bool) -> None:
        """Estimates queries (points, original indices) with regions grown until exact.

        A region over the budget is handled by narrowing it (when the queries' own box is
        small enough), else by splitting the queries, and for a single query (or copies of one
        point) by streaming.
        """
        # Entries: queries, their original indices, margin, whether the region is bounded in
        # z, whether an over-budget region may be narrowed.
        stack = [(qxyz, qidx, margin, in_z, True)]
        while stack:
            qxyz, qidx, margin, in_z, may_narrow = stack.pop()
            region = _region(qxyz, margin, in_z)
            covers = bool(np.all(region[:3] <= self.bbox[:3])
                          and np.all(region[3:] >= self.bbox[3:]))
            got = self._gather(region, self.limit)
            if got is None:  # the region holds too many points for the budget
                edges, within = self._margin_counts(qxyz, region, margin, in_z)
                if may_narrow and within[0] <= self.limit // 2:
                    k = int(np.flatnonzero(within <= self.limit)[-1])
                    stack.append((qxyz, qidx, float(edges[k]), in_z, False))
                elif len(qidx) > 1 and _extent(qxyz) > 0:
                    stack += _halves(qxyz, qidx, margin, in_z)
                else:
                    self._solve_single(qxyz, qidx, region, margin, in_z, stack)
                continue
            pxyz, pidx = got
            if len(pidx) < self.p:
                if covers:
                    raise InputError(f"fewer than {self.p} points in the scene")
                stack.append((qxyz, qidx, self._wider(margin, qxyz), in_z, may_narrow))
                continue
            cloud = Cloud(pxyz, threads=self.engine.threads)
            pos = np.searchsorted(pidx, qidx)
            slack = 4e-6 * _extent(pxyz)  # >> float32 rounding of local distances
            if covers:
                ok = np.ones(len(qidx), dtype=bool)
            else:
                dist = _inside_distance(qxyz, region)
                # A cheap upper bound of r_P first; the kNN only where it is not enough.
                rp = _voxel_bound(pxyz, qxyz, self.voxel, self.p)
                need = rp + slack > dist
                self.knn_checked += int(need.sum())
                if need.any():
                    rp[need] = self._radius(cloud, pos[need])
                ok = rp + slack <= dist
            if ok.any():
                self._emit(qidx[ok], self._estimate(cloud, pos[ok], pidx))
            del cloud, pxyz, pidx
            if not ok.all():
                bad = ~ok
                self.recomputed += int(bad.sum())
                new_margin = _RETRY_MARGIN * float((rp + slack)[bad].max())
                # After a narrowed region failed, an over-budget retry splits instead.
                stack.append((qxyz[bad], qidx[bad], new_margin, True, may_narrow))

    def _wider(self, margin: float, qxyz: np.ndarray) -> float:
        """A margin strictly larger than `margin`, even from 0 (a narrowed region) around a
        single query or coincident queries (extent 0): at least the tile's voxel side, or a
        millionth of the scene's extent."""
        floor = max(self.voxel, 1e-6 * _extent(self.bbox.reshape(2, 3)))
        return max(2.0 * margin + _extent(qxyz), floor)

    def _margin_counts(self, qxyz: np.ndarray, region: np.ndarray, margin: float,
                       in_z: bool, bins: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """(bins + 1,) margins m_k = k margin / bins and the points in the region of each."""
        lo, hi = qxyz.min(axis=0), qxyz.max(axis=0)
        edges = margin * np.arange(bins + 1) / bins
        counts = np.zeros(bins + 1, dtype=np.int64)
        for xyz, _ in self._region_pieces(region):
            outside = np.maximum(np.maximum(lo - xyz, xyz - hi), 0.0)
            if not in_z:
                outside[:, 2] = 0.0
            at = np.minimum(np.searchsorted(edges, outside.max(axis=1)), bins)
            counts += np.bincount(at, minlength=bins + 1)
        return edges, np.cumsum(counts)

    def _solve_single(self, qxyz: np.ndarray, qidx: np.ndarray, region: np.ndarray,
                      margin: float, in_z: bool, stack: list) -> None:
        """One query, or copies of one point, whose region is over the budget: their P nearest
        by streaming the region. Copies share their P nearest (the same distances, ties by
        index), so one stream serves them all."""
        order = np.argsort(qidx, kind="stable")
        qxyz, qidx = qxyz[order], qidx[order]
        best_xyz, best_idx = qxyz, qidx
        for xyz, idx in self._region_pieces(region):
            keep = ~np.isin(idx, best_idx)
            cand_idx = np.concatenate([best_idx, idx[keep]])
            cand_xyz = np.concatenate([best_xyz, xyz[keep]])
            order = np.argsort(cand_idx, kind="stable")
            cand_idx, cand_xyz = cand_idx[order], cand_xyz[order]
            if len(cand_idx) <= self.p:
                best_xyz, best_idx = cand_xyz, cand_idx
                continue
            cloud = Cloud(cand_xyz, threads=self.engine.threads)
            at = np.searchsorted(cand_idx, qidx)
            nb, _ = cloud.knn(at[:1], self.p)
            # The queries stay candidates: with more than P copies, ties go to lower indices
            # and the P nearest need not include a query (the final kNN ranks them the same).
            chosen = np.union1d(nb[0], at)
            best_xyz, best_idx = cand_xyz[chosen], cand_idx[chosen]
        rp = float(np.sqrt(((best_xyz - qxyz[0]) ** 2).sum(axis=1)).max())
        slack = 1e-6 * (_extent(best_xyz) + rp)
        if len(best_idx) >= self.p and rp + slack <= float(_inside_distance(qxyz, region)[0]):
            cloud = Cloud(best_xyz, threads=self.engine.threads)
            self._emit(qidx, self._estimate(cloud, np.searchsorted(best_idx, qidx), best_idx))
        else:
            self.recomputed += len(qidx)
            wider = (_RETRY_MARGIN * (rp + slack) if len(best_idx) >= self.p
                     else self._wider(margin, qxyz))
            stack.append((qxyz, qidx, max(wider, self._wider(0.0, qxyz)), True, False))

    def _estimate(self, cloud: Cloud, pos: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Normals of cloud points `pos`; `ids` (n,) are the cloud's original indices. The
        engine's progress within the call is passed on, so that a scene of one or a few large
        tiles does not sit at 0 until its first tile is done."""
        if self.progress is None:
            return self.engine.estimate(cloud, pos)
        report, done, total, share = self.progress, self.done, self.total, len(pos)

        def within(part: int, of: int) -> None:
            report(done + share * min(part, of) // max(of, 1), total)

        return self.engine.estimate(cloud, pos, progress=within)

    def _radius(self, cloud: Cloud, pos: np.ndarray) -> np.ndarray:
        """(B,) float64 distance from each query to its P-th nearest point in `cloud`."""
        out = np.empty(len(pos))
        step = self.knn_step
        for s in range(0, len(pos), step):
            _, d2 = cloud.knn(pos[s:s + step], self.p)
            out[s:s + step] = np.sqrt(d2[:, -1].astype(np.float64))
            del d2
        return out

    def _region_pieces(self, region: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for t in self.tiling.overlapping(region):
            for xyz, idx in self.source.pieces(int(t)):
                inside = np.all((xyz >= region[:3]) & (xyz <= region[3:]), axis=1)
                if inside.any():
                    yield xyz[inside], idx[inside]

    def _gather(self, region: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Points in `region` sorted by original index, or None if more than `cap`."""
        xs, ids, total = [], [], 0
        for xyz, idx in self._region_pieces(region):
            total += len(idx)
            if total > cap:
                return None
            xs.append(xyz)
            ids.append(idx)
        if not ids:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        idx = np.concatenate(ids)
        order = np.argsort(idx, kind="stable")
        return np.concatenate(xs)[order], idx[order]

    def _emit(self, idx: np.ndarray, normals: np.ndarray) -> None:
        self.sink(idx, normals)
        self.done += len(idx)
        if self.progress is not None:
            self.progress(self.done, self.total)


def _region(qxyz: np.ndarray, margin: float, in_z: bool) -> np.ndarray:
    """(6,) closed box: the queries' bounding box widened by `margin` (in z only if `in_z`)."""
    lo = qxyz.min(axis=0) - margin
    hi = qxyz.max(axis=0) + margin
    if not in_z:
        lo[2], hi[2] = -np.inf, np.inf
    return np.concatenate([lo, hi])


def _voxel_bound(points: np.ndarray, queries: np.ndarray, side: float, p: int) -> np.ndarray:
    """(B,) float64 upper bounds of r_P for `queries` (rows of the (n, 3) `points`).

    With points binned in cubic voxels of `side`, the 27 voxels around a query's voxel lie
    within 2 sqrt(3) side of it; if they hold at least P points, r_P <= 2 sqrt(3) side. Queries
    without that many get +inf.
    """
    out = np.full(len(queries), np.inf)
    if not side > 0 or len(points) < p:
        return out
    lo = points.min(axis=0) - side
    dims = np.floor((points.max(axis=0) - lo) / side).astype(np.int64) + 3
    if np.prod(dims.astype(np.float64)) > 2.0**62:
        return out
    def key(v: np.ndarray) -> np.ndarray:
        return (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    keys, counts = np.unique(key(np.floor((points - lo) / side).astype(np.int64)),
                             return_counts=True)
    qv = np.floor((queries - lo) / side).astype(np.int64)
    total = np.zeros(len(queries), dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                k = key(qv + np.array([dx, dy, dz]))
                at = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
                total += np.where(keys[at] == k, counts[at], 0)
    out[total >= p] = 2.0 * math.sqrt(3.0) * side
    return out


def _inside_distance(xyz: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(n,) float64 distance from each point (inside `region`) to the region's boundary."""
    return np.minimum(xyz - region[:3], region[3:] - xyz).min(axis=1)


def _extent(xyz: np.ndarray) -> float:
    return float(np.ptp(xyz, axis=0).max()) if len(xyz) else 0.0


def _halves(qxyz: np.ndarray, qidx: np.ndarray, margin: float, in_z: bool) -> list:
    """Splits queries at the median of their widest axis (both halves keep index order)."""
    axis = int(np.argmax(np.ptp(qxyz, axis=0)))
    below = qxyz[:, axis] <= np.median(qxyz[:, axis])
    if below.all() or not below.any():
        below = np.arange(len(qidx)) < len(qidx) // 2
    return [(qxyz[below], qidx[below], margin, in_z, True),
            (qxyz[~below], qidx[~below], margin, in_z, True)]


# ---------------------------------------------------------------------------------------------
# LAS/LAZ files


def _import_laspy() -> ModuleType:
    try:
        import laspy
    except ImportError as exc:
        raise PointCloudFileError(
            "LAS/LAZ needs laspy: pip install 'laspy[lazrs]'"
        ) from exc
    return laspy


def _read_header(laspy: ModuleType, path: Path) -> Any:
    las_io.check_record_counts(path)
    try:
        with las_io.panics_as_errors(path), laspy.open(path) as reader:
            las_io.check_point_data(path, reader.header)
            return copy.deepcopy(reader.header)
    except las_io.read_errors(laspy) as exc:
        if isinstance(exc, PointCloudFileError):
            raise
        raise las_io.unreadable(path, exc) from exc


def _chunks(laspy: ModuleType, path: Path, chunk_points: int) -> Iterator[Any]:
    with las_io.panics_as_errors(path):
        try:
            with laspy.open(path) as reader:
                yield from reader.chunk_iterator(chunk_points)
        except las_io.read_errors(laspy) as exc:
            raise las_io.unreadable(path, exc) from exc


def _spill_coordinates(laspy: ModuleType, src: Path, coords: Path, chunk_points: int,
                       n: int, inspect: Callable[[Any], None]) -> np.ndarray:
    """Writes scaled (N, 3) float64 coordinates to `coords`, calling `inspect` on each laspy
    chunk; returns the (6,) bounding box."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    count = 0
    with open(coords, "wb") as f:
        for chunk in _chunks(laspy, src, chunk_points):
            xyz = np.stack([np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], axis=1)
            lo = np.minimum(lo, xyz.min(axis=0))
            hi = np.maximum(hi, xyz.max(axis=0))
            inspect(chunk)
            xyz.tofile(f)
            count += len(xyz)
    if count != n:
        raise PointCloudFileError(f"{src}: the header says {n} points, the file holds {count}")
    return np.concatenate([lo, hi])


def _read_coords(path: Path, n: int, chunk_points: int) -> Iterator[np.ndarray]:
    with open(path, "rb") as f:
        for _ in range(0, n, chunk_points):
            yield np.fromfile(f, dtype=np.float64, count=3 * chunk_points).reshape(-1, 3)


def _read_normals(f: Any, start: int, count: int) -> np.ndarray:
    f.seek(start * 12)
    return np.fromfile(f, dtype=np.float32, count=3 * count).reshape(-1, 3)


def _orient_file_mst(laspy: ModuleType, src: Path, normals_file: Path, n: int,
                     threads: int) -> None:
    """Orients all normals at once (MST needs the whole graph), in place in `normals_file`."""
    from .orient import orient_normals

    xyz = np.empty((n, 3))
    done = 0
    for chunk in _chunks(laspy, src, 1_000_000):
        m = len(chunk)
        xyz[done:done + m] = np.stack([np.asarray(chunk.x), np.asarray(chunk.y),
                                       np.asarray(chunk.z)], axis=1)
        done += m
    normals = np.fromfile(normals_file, dtype=np.float32).reshape(n, 3)
    normals = orient_normals(xyz, normals, method="mst", threads=threads)
    del xyz
    normals.tofile(normals_file)


@dataclass(frozen=True)
class Facing:
    """How an out-of-core writer orients each chunk of normals: towards a fixed `viewpoint`
    (3,), towards a `trajectory` at each point's gps_time, or upwards (`up`: n_z >= 0)."""

    viewpoint: np.ndarray | None = None
    trajectory: Trajectory | None = None
    up: bool = False

    @classmethod
    def of(cls, orient: str | None, viewpoint: np.ndarray | Trajectory | None
           ) -> Facing | None:
        """The facing of checked options (see :func:`_validation.viewpoint_for`); None
        when the normals stay unoriented."""
        if orient == "up":
            return cls(up=True)
        if isinstance(viewpoint, Trajectory):
            return cls(trajectory=viewpoint)
        return None if viewpoint is None else cls(viewpoint=np.asarray(viewpoint, np.float64))

    def apply(self, normals: np.ndarray, chunk: Any, what: str) -> np.ndarray:
        """`normals` (M, 3) of the laspy `chunk`'s points, oriented (in place for `up`)."""
        from .orient import face_up, orient_normals

        if self.up:
            face_up(normals)
            return normals
        xyz = np.stack([np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], axis=1)
        here = self.viewpoint
        if self.trajectory is not None:  # the sensor at each point's time
            here = self.trajectory.positions_at(np.asarray(chunk.gps_time), what)
        return orient_normals(xyz, normals, method="viewpoint", viewpoint=here)


def _check_tile_size(tile_size: object) -> None:
    if tile_size is None:
        return
    try:  # any real number (0-d arrays, Fractions); not text or bools
        value = (float("nan") if isinstance(tile_size, (bool, str, bytes))
                 else float(tile_size))  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"tile_size must be a positive finite number or None, not "
                         f"{tile_size!r}")


def _write_las(laspy: ModuleType, src: Path, dst: Path, normals_file: Path, n: int,
               chunk_points: int, facing: Facing | None) -> None:
    """Copies `src` point by point to `dst` (atomically) with normals as extra dimensions,
    oriented as `facing` says when given."""
    header = _read_header(laspy, src)
    evlrs = header.evlrs if header.version.minor >= 4 and header.evlrs else None
    unfit = las_io.unfit_normal_dimensions(header)  # integers: replaced by float32
    present = set(header.point_format.extra_dimension_names) - set(unfit)
    missing = [name for name in NORMAL_DIMENSIONS if name not in present]
    if missing:
        las_io.edit_extra_dims(header, remove=unfit, add=[
            laspy.ExtraBytesParams(name=name, type=np.float32) for name in missing])
    compress = dst.suffix.lower() == ".laz"
    with atomic_output(dst) as tmp, open(normals_file, "rb") as nf:
        with laspy.open(tmp, mode="w", header=header, do_compress=compress) as writer:
            done = 0
            for chunk in _chunks(laspy, src, chunk_points):
                m = len(chunk)
                normals = _read_normals(nf, done, m)
                if facing is not None:
                    normals = facing.apply(normals, chunk, str(src))
                if compress:
                    las_io.check_laz_waveforms(header.point_format.id, chunk, dst)
                out = laspy.ScaleAwarePointRecord.zeros(m, header=writer.header)
                for name in chunk.array.dtype.names:
                    out.array[name] = chunk.array[name]
                for axis, name in enumerate(NORMAL_DIMENSIONS):
                    out[name] = normals[:, axis]
                writer.write_points(out)
                done += m
            if evlrs:
                writer.write_evlrs(evlrs)
