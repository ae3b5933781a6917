"""Bilateral smoothing of unoriented normals, the step fast mode ends with, for any normals."""

from __future__ import annotations

import numpy as np

from ._validation import is_int, is_real
from .cloud import _check_count, _cloud_and_queries
from .engine import (
    DEFAULT_FAST_SMOOTHING,
    DEFAULT_FAST_SMOOTHING_FIT,
    SMOOTHING_ANGLE_SCALE,
    check_smoothing_fit,
)
from .errors import InputError


def smooth_normals(
    points: object,
    normals: object,
    k: int = DEFAULT_FAST_SMOOTHING,
    indices: object = None,
    angle_scale: float = SMOOTHING_ANGLE_SCALE,
    threads: int | None = None,
    fit: str = DEFAULT_FAST_SMOOTHING_FIT,
    min_k: int = 0,
) -> np.ndarray:
    """Each normal re-estimated from its k nearest points' normals, with weights.

    A neighbour's weight falls with its distance (relative to the k-th neighbour's) and with its
    angle to the point's own normal, so normals across a sharp edge hardly mix; signs are
    ignored. With ``fit="linear"`` the result is the point's value of a weighted linear fit of
    the normals over the tangent plane, with ``"constant"`` their weighted mean (formulas in
    cpp/include/hsurf/smoothing.hpp).

    Args:
        points: (N, 3) coordinates or a :class:`Cloud`.
        normals: (N, 3) real normals of all points, any length and sign; a row with a NaN, or
            of zero length, is unknown: it is not used and its result is NaN.
        k: neighbourhood size (the point itself included), 1 <= k <= N; 1 returns the
            normals unchanged (made unit length).
        indices: optional (B,) indices of the points to smooth (all points use `normals`).
        angle_scale: > 0, in units of 1 - |cos|: at 0.1 a neighbour 24 degrees away from the
            point's normal counts half as much as a parallel one.
        threads: threads of the k-NN and the smoothing (default: all CPUs; a :class:`Cloud`
            brings its own).
        fit: "linear" or "constant".
        min_k: 0 (default), 1 or >= k: every point uses k neighbours. 1 < min_k < k: each
            point's own k, from min_k on a smooth surface to k where its :func:`local_noise`
            reaches 0.10 (log-linear in between from 0.03), as fast mode's
            `fast_smoothing_min`.
    Returns:
        (N, 3) or (B, 3) float32 unit normals; an empty cloud or empty `indices` give an
        empty (0, 3) array.
    Raises:
        InputError: bad points, normals (shape, dtype, infinite values) or indices, k outside
            [1, N], min_k negative or not an integer, angle_scale not a positive number, or
            an unknown fit.
    """
    cloud, queries = _cloud_and_queries(points, indices, threads)
    n = 0 if cloud is None else len(cloud)
    unit = _unit_normals(normals, n)
    if cloud is not None:
        _check_count(k, "k", n)
    elif not is_int(k) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    if not is_real(angle_scale) or not np.isfinite(angle_scale) or angle_scale <= 0:
        raise InputError(f"angle_scale must be a positive number, got {angle_scale!r}")
    check_smoothing_fit(fit, "fit")
    if not is_int(min_k) or min_k < 0:
        raise InputError(f"min_k must be a non-negative integer, got {min_k!r}")
    if cloud is None or (queries is not None and queries.size == 0):
        return np.zeros((0, 3), dtype=np.float32)
    return cloud._native.smooth_normals(unit, queries, neighbors=int(k),
                                        angle_scale=float(angle_scale), threads=cloud.threads,
                                        fit=fit, min_neighbors=int(min(min_k, 2**31 - 1)))


def local_noise(points: object, indices: object = None, threads: int | None = None) -> np.ndarray:
    """How far each point's neighbourhood scatters about a smooth surface.

    For each point, its 32 nearest points (itself included; all points of a smaller cloud) are
    fitted by least squares with a quadric height field over their PCA frame; the result is
    the RMS residual divided by their mean distance to the point. Dimensionless: 0 on a plane
    or a quadric, growing with noise relative to the point spacing (a cloud of 100,000 points
    on a shape with 0.12 % of its bounding-box diagonal as Gaussian noise gives about 0.15,
    with 0.6 % about 0.4). It drives the adaptive smoothing (`min_k` of
    :func:`smooth_normals`, `fast_smoothing_min` of :class:`~hsurf.Engine`).

    Args:
        points: (N, 3) coordinates or a :class:`Cloud`.
        indices: optional (B,) indices of the points to measure.
        threads: threads (default: all CPUs; a :class:`Cloud` brings its own).
    Returns:
        (N,) or (B,) float32; 0 where fewer than 7 points are available or they coincide.
        An empty cloud or empty `indices` give an empty array.
    Raises:
        InputError: bad points or indices.
    """
    cloud, queries = _cloud_and_queries(points, indices, threads)
    if cloud is None or (queries is not None and queries.size == 0):
        return np.zeros(0, dtype=np.float32)
    return cloud._native.local_noise(queries, threads=cloud.threads)


#: rows normalised per block in float64 (24 MiB of working copy each, whatever N is)
UNIT_BLOCK_ROWS = 1 << 20


def _unit_normals(normals: object, n: int) -> np.ndarray:
    """(n, 3) float32 unit rows of `normals`; NaN rows where unknown (NaN or zero length).

    Works through blocks of :data:`UNIT_BLOCK_ROWS` rows, so the float64 working copy stays
    small beside the (n, 3) float32 result at any n.
    """
    try:
        array = np.asarray(normals)
    except (TypeError, ValueError) as exc:
        raise InputError(f"normals cannot be read as an array: {exc}") from exc
    if array.shape != (n, 3):
        raise InputError(f"normals must have shape ({n}, 3) like the points, got {array.shape}")
    if array.dtype.kind not in "iuf":
        raise InputError(f"normals must be real numbers, got dtype {array.dtype}")
    result = np.empty((n, 3), dtype=np.float32)
    infinite_rows: list[np.ndarray] = []
    for start in range(0, n, UNIT_BLOCK_ROWS):
        block = array[start:start + UNIT_BLOCK_ROWS].astype(np.float64)
        infinite = np.isinf(block).any(axis=1)
        if infinite.any():
            infinite_rows.append(start + np.flatnonzero(infinite))
        if infinite_rows:
            continue  # only counting them now, for the error
        with np.errstate(invalid="ignore", divide="ignore"):
            block /= np.abs(block).max(axis=1, keepdims=True)  # no overflow in 1e300s' norm
            block /= np.linalg.norm(block, axis=1, keepdims=True)
        block[~np.isfinite(block).all(axis=1)] = np.nan  # NaN rows and zero rows
        result[start:start + len(block)] = block
    if infinite_rows:
        rows = np.concatenate(infinite_rows)
        raise InputError(f"normals contain infinite values in {rows.size} row(s), e.g. row "
                         f"{rows[0]}")
    return result
