"""Input checks done in Python before native code runs, so errors name the problem clearly."""

from __future__ import annotations

import os

import numpy as np

from ._arrays import as_real
from .errors import InputError
from .trajectory import Trajectory

#: Most threads any call accepts (the native core refuses more, see cpp/include/hsurf/parallel.hpp).
MAX_THREADS = 1024

#: Rows checked per step by the finiteness test, so its temporaries stay small for any N.
_CHECK_ROWS = 1 << 20


#: Engine modes: "auto" (fast when the model has a point head), "per-point", "fast".
MODES = ("auto", "per-point", "fast")


def check_mode(mode: object) -> str:
    """`mode` if it is one of :data:`MODES`, else an InputError naming the choices."""
    if not isinstance(mode, str) or mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(map(repr, MODES))}, not {mode!r}")
    return mode


def default_threads() -> int:
    """Number of CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def check_threads(threads: int | None) -> int:
    """`threads` as an int in [1, MAX_THREADS]; None means all CPUs this process may use."""
    if threads is None:
        return min(default_threads(), MAX_THREADS)
    if not is_int(threads) or threads < 1:
        raise InputError(f"threads must be a positive integer, not {threads!r}")
    if threads > MAX_THREADS:
        raise InputError(f"threads = {threads} is more than the {MAX_THREADS} hsurf supports")
    return int(threads)


def is_int(value: object) -> bool:
    """Whether `value` is an integer (bool excluded)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_real(value: object) -> bool:
    """Whether `value` is a real number (bool excluded)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def check_memory_budget(memory_budget_mb: object) -> float:
    """`memory_budget_mb` (MiB) as a float; InputError unless it is a positive, finite number."""
    if not is_real(memory_budget_mb) or not 0 < memory_budget_mb < float("inf"):
        raise InputError(f"memory_budget_mb must be a positive number, not {memory_budget_mb!r}")
    return float(memory_budget_mb)


def as_points(points: object) -> np.ndarray:
    """Returns `points` as an (N, 3) float32 or float64 array (no copy when already one).

    Any real dtype is accepted (integers and float16 are converted to float64); strides may be
    arbitrary. Raises InputError for other shapes, non-numeric dtypes and non-finite values.
    """
    if hasattr(points, "points") and not isinstance(points, np.ndarray):
        points = np.asarray(points.points)  # open3d.geometry.PointCloud and similar
    try:
        array = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise InputError(f"points cannot be read as an array: {exc}") from exc
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {array.shape}")
    converted = ""
    if array.dtype not in (np.float32, np.float64) or not array.dtype.isnative:
        if array.dtype.kind not in "iuf":
            raise InputError(f"points must be real numbers, got dtype {array.dtype}")
        if array.dtype.kind == "f" and array.dtype.itemsize > 8:
            converted = " (after conversion to float64)"
        with np.errstate(over="ignore"):  # overflow is reported below as infinite rows
            array = array.astype(np.float64)
    bad = _non_finite_rows(array)
    if bad.size:
        shown = ", ".join(str(i) for i in bad[:5]) + (", ..." if bad.size > 5 else "")
        raise InputError(
            f"points contain NaN or infinite coordinates{converted} in {bad.size} row(s): "
            f"{shown}; remove them first (e.g. points[np.isfinite(points).all(axis=1)])"
        )
    return array


def _non_finite_rows(array: np.ndarray) -> np.ndarray:
    """Indices of the rows of an (N, 3) float array holding NaN or inf, checked in chunks."""
    found = []
    for start in range(0, array.shape[0], _CHECK_ROWS):
        block = array[start:start + _CHECK_ROWS]
        finite = np.isfinite(block).all(axis=1)
        if not finite.all():
            found.append(np.flatnonzero(~finite) + start)
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


def as_indices(indices: object, count: int) -> np.ndarray:
    """Returns `indices` as a contiguous 1-D int64 array of values in [0, count).

    Integer dtypes only: booleans (a mask: use ``np.flatnonzero(mask)``) and floats are refused
    rather than converted.
    """
    try:
        array = np.asarray(indices)
    except (TypeError, ValueError) as exc:
        raise InputError(f"indices cannot be read as an array: {exc}") from exc
    if array.ndim != 1:
        raise InputError(f"indices must be one-dimensional, got shape {array.shape}")
    if array.size == 0:
        return np.zeros(0, dtype=np.int64)
    if array.dtype.kind == "b":
        raise InputError("indices must be integers, got a boolean array (for a mask, pass "
                         "np.flatnonzero(mask))")
    if array.dtype.kind not in "iu":
        raise InputError(f"indices must be integers, got dtype {array.dtype}")
    lo, hi = int(array.min()), int(array.max())
    if lo < 0 or hi >= count:
        bad = lo if lo < 0 else hi
        raise InputError(f"index {bad} is out of range for a cloud of {count} points")
    return np.ascontiguousarray(array, dtype=np.int64)


def as_viewpoint(viewpoint: object) -> np.ndarray:
    """A sensor position as (3,) float64; None means the origin."""
    vp = np.zeros(3) if viewpoint is None else as_real(viewpoint, "viewpoint")
    if vp.shape != (3,) or not np.isfinite(vp).all():
        raise InputError(f"viewpoint must be 3 finite numbers, got {viewpoint!r}")
    return vp


def viewpoint_for(orient: str | None, viewpoint: object) -> np.ndarray | Trajectory | None:
    """The (3,) float64 `viewpoint` (default the origin), or the :class:`Trajectory` given, for
    ``orient="viewpoint"``, else None; InputError for a viewpoint given with another `orient`
    (it would be ignored)."""
    if isinstance(viewpoint, Trajectory) and orient != "viewpoint":
        raise InputError(f"a trajectory is only used by orient='viewpoint', not orient={orient!r}")
    if orient == "viewpoint":
        return viewpoint if isinstance(viewpoint, Trajectory) else as_viewpoint(viewpoint)
    if viewpoint is not None:
        raise InputError(f"viewpoint is only used by orient='viewpoint', not orient={orient!r}")
    return None
