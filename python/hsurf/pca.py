"""Classical PCA normals (the baseline hsurf is compared with), from the same native core."""

from __future__ import annotations

import numpy as np

from ._validation import is_int
from .cloud import _check_count, _cloud_and_queries
from .errors import InputError


def pca_normals(
    points: object, k: int = 32, indices: object = None, threads: int | None = None
) -> np.ndarray:
    """Unoriented PCA normals: the least-variance axis of each point's k nearest neighbours.

    Args:
        points: (N, 3) coordinates or a :class:`Cloud`.
        k: neighbourhood size (the point itself included), 3 <= k <= N.
        indices: optional (B,) indices of the points to estimate.
    Returns:
        (N, 3) or (B, 3) float32 unit normals; NaN rows where all k neighbours coincide. An
        empty cloud or empty `indices` give an empty (0, 3) array.
    Raises:
        InputError: bad points or indices, or k outside [3, N].
    """
    cloud, queries = _cloud_and_queries(points, indices, threads)
    if cloud is None:
        if not is_int(k) or k < 3:
            raise InputError(f"k must be an integer >= 3, got {k!r}")
        return np.zeros((0, 3), dtype=np.float32)
    _check_count(k, "k", len(cloud), minimum=3)
    if queries is None:
        queries = np.arange(len(cloud), dtype=np.int64)
    if queries.size == 0:
        return np.zeros((0, 3), dtype=np.float32)
    out = np.empty((len(queries), 3), dtype=np.float32)
    chunk = max(1, 4_000_000 // max(k, 1))  # bounds the temporary patch array (~48 MB)
    for start in range(0, len(queries), chunk):
        _, rotations, scales = cloud.patches(queries[start:start + chunk], k)
        normals = rotations[:, :, 2]
        normals[scales == 0] = np.nan
        out[start:start + chunk] = normals
    return out
