"""Cloud: a point set with its KD-tree, and the patch function shared by training and inference."""

from __future__ import annotations

import numpy as np

from . import _engine
from ._validation import as_indices, as_points, check_threads
from .errors import InputError


class Cloud:
    """An (N, 3) point set re-centred on a float64 origin, with a KD-tree built on first use.

    Args:
        points: (N, 3) coordinates, any real dtype and strides (float32/float64 are not copied
            before the native conversion). Units are the caller's (metres for LiDAR).
        threads: threads for building the tree and for batch queries (default: all CPUs).
    """

    def __init__(self, points: object, threads: int | None = None) -> None:
        array = as_points(points)
        if array.shape[0] == 0:
            raise InputError("the point cloud is empty")
        self.threads = check_threads(threads)
        self._native = _engine.Cloud(array, threads=self.threads)

    def __len__(self) -> int:
        return int(self._native.size)

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 origin the coordinates are stored relative to (bounding-box centre)."""
        return np.asarray(self._native.origin, dtype=np.float64)

    def knn(self, queries: object, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest points of each query point (itself included), nearest first.

        Args:
            queries: (B,) integer point indices.
            k: neighbours per query, 1 <= k <= len(self).
        Returns:
            indices (B, k) int64 and squared distances (B, k) float32, ties by lower index
            (so when more than k points coincide with a query, the k of lowest index, which
            need not include the query itself).
        """
        q = as_indices(queries, len(self))
        _check_count(k, "k", len(self))
        return self._native.knn(q, int(k), threads=self.threads)

    def patches(
        self, queries: object, patch_size: int, return_neighbors: bool = False
    ) -> tuple[np.ndarray, ...]:
        """Network input patches for query points (see :func:`extract_patches`)."""
        q = as_indices(queries, len(self))
        _check_count(patch_size, "patch_size", len(self), minimum=2)
        return self._native.patches(
            q, int(patch_size), return_neighbors=bool(return_neighbors), threads=self.threads
        )


def _cloud_and_queries(
    points: object, indices: object, threads: int | None
) -> tuple[Cloud | None, np.ndarray | None]:
    """`points` as a :class:`Cloud` (one is used as it is) and `indices` checked against it
    (None when None). A cloud without rows gives None, after checking that `indices` is empty
    too (any index into it is out of range)."""
    if not isinstance(points, Cloud):
        array = as_points(points)
        if array.shape[0] == 0:
            as_indices([] if indices is None else indices, 0)
            return None, None
        points = Cloud(array, threads=threads)
    return points, None if indices is None else as_indices(indices, len(points))


def _check_count(value: object, name: str, n: int, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, not {value!r}")
    if value < minimum or value > n:
        raise InputError(
            f"{name} = {value} must be between {minimum} and the number of points ({n})"
        )


def extract_patches(
    points: object,
    indices: object,
    patch_size: int,
    threads: int | None = None,
    return_neighbors: bool = False,
) -> tuple[np.ndarray, ...]:
    """Patches of the `patch_size` nearest points of each query, in its PCA frame.

    For a query q with neighbours p_j (q included, nearest first), ``patch[j] = ((p_j - q) / r)
    @ R`` where r = max_j |p_j - q| and the columns of R (det +1) are the principal axes of the
    scaled neighbourhood in descending order of variance: the last axis approximates the
    normal. Signs: axes 0 and 1 have their largest-magnitude component positive, axis 2 is
    their cross product. A normal n in the patch frame is ``R @ n`` in the world frame.

    Args:
        points: (N, 3) coordinates (see :class:`Cloud`).
        indices: (B,) integer query indices.
        patch_size: P, 2 <= P <= N.
        return_neighbors: also return the neighbours' indices.
    Returns:
        patches (B, P, 3) float32, rotations (B, 3, 3) float32, scales r (B,) float32 in input
        units (0 for a neighbourhood of coincident points, whose patch is all zeros), and with
        `return_neighbors` the neighbour indices (B, P) int64.
    """
    return Cloud(points, threads=threads).patches(indices, patch_size, return_neighbors)
