"""Consistent signs for unoriented normals: towards a viewpoint, or by MST propagation.

Estimated normals (PCA or learned) are defined up to sign. :func:`orient_normals` chooses the
signs, either from a viewpoint (a LiDAR sensor position: each normal faces it) or, for scans
without one, by propagating a consistent sign over the minimum spanning tree of a kNN graph
(Hoppe et al., "Surface reconstruction from unorganized points", SIGGRAPH 1992).
"""

from __future__ import annotations

import numpy as np

from ._arrays import as_real
from ._validation import as_points, as_viewpoint
from .cloud import Cloud
from .errors import InputError
from .trajectory import Trajectory

__all__ = ["orient_normals"]

#: Added to every edge weight: scipy's sparse graphs treat a stored 0 as "no edge".
_WEIGHT_FLOOR = 1e-6
#: Seeds whose normal is closer than this (|cos|) to perpendicular to the radial direction fall
#: back to "up" (open surfaces such as terrain, whose farthest point lies on the rim).
_RADIAL_MIN_COS = 0.5


def orient_normals(
    points: object,
    normals: object,
    method: str = "viewpoint",
    viewpoint: object = None,
    k: int = 16,
    threads: int | None = None,
    times: object = None,
) -> np.ndarray:
    """Flips normals to a consistent orientation.

    Args:
        points: (N, 3) coordinates (any real dtype; float64 keeps survey offsets exact).
        normals: (N, 3) normals (any length; the sign is all that changes). NaN rows stay NaN.
        method: ``"viewpoint"``: each normal is flipped to face `viewpoint`, i.e. so that
            ``dot(n_i, viewpoint - p_i) >= 0``. ``"mst"``: signs propagate over the minimum
            spanning tree of the symmetric kNN graph (k neighbours per point, edge weight
            ``1 - |n_i . n_j|``), each tree edge making ``n_i . n_j >= 0``; see Notes.
            ``"up"``: each normal is flipped to point upwards, ``n_z >= 0`` (airborne scans,
            as PDAL's ``filters.normal`` does with ``always_up``; a horizontal normal keeps
            its sign).
        viewpoint: for ``"viewpoint"``, the sensor position in the points' units: (3,) for
            all points (default: the origin), or (N, 3), one per point (e.g. each point's own
            scanner in a file of several scans: an E57 file's ``_scan_origins[scan]``), or a
            :class:`hsurf.Trajectory` with `times`: each point towards where a moving sensor
            was at its time.
        k: neighbours per point for ``"mst"`` (the point itself not counted).
        threads: threads for the kNN search (default: all CPUs).
        times: (N,) time of each point (e.g. LAS ``gps_time``), with a Trajectory only.
    Returns:
        (N, 3) float32: the input normals with flipped signs where needed (lengths kept).

    Notes:
        ``"mst"`` runs on the points with finite normals only (NaN rows neither receive nor pass
        on a sign). Every connected component of the kNN graph is oriented on its own, from a
        seed: the point farthest from the component's centroid, whose normal is made to point
        away from the centroid (on a closed surface the normal at the farthest point is
        radial, so this orients closed shapes outward). When that normal is nearly
        perpendicular to the radial direction (|cos| < 0.5: an open surface such as ground,
        whose farthest point is on its rim), the seed's normal points up (+z) instead.
        Memory and time are O(N k): a sparse graph, Kruskal's MST and one breadth-first
        search (scipy.sparse.csgraph); no dense matrices.
    """
    pts = as_points(points)
    nrm = as_real(normals, "normals", np.float32)  # a copy: the result
    if nrm.shape != pts.shape:
        raise InputError(f"normals must have shape {pts.shape}, got {nrm.shape}")
    infinite = np.isinf(nrm).any(axis=1)
    if infinite.any():
        raise InputError(f"normals of {int(infinite.sum())} points are infinite (first: row "
                         f"{int(np.flatnonzero(infinite)[0])}); NaN rows mean unknown normals")
    if isinstance(viewpoint, Trajectory) != (times is not None):
        raise InputError("times go with a Trajectory viewpoint, and a Trajectory needs times")
    if method == "viewpoint":
        if isinstance(viewpoint, Trajectory):
            stamps = as_real(times, "times")
            if stamps.shape != (len(pts),):
                raise InputError(f"times must have shape ({len(pts)},), got {stamps.shape}")
            viewpoint = viewpoint.positions_at(stamps)
        _orient_towards(pts, nrm, _viewpoints(viewpoint, len(pts)))
        return nrm
    if method == "mst":
        if viewpoint is not None:
            raise InputError("viewpoint is only used by method='viewpoint'")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise InputError(f"k must be a positive integer, not {k!r}")
        _orient_mst(pts, nrm, int(k), threads)
        return nrm
    if method == "up":
        if viewpoint is not None:
            raise InputError("viewpoint is only used by method='viewpoint'")
        face_up(nrm)
        return nrm
    raise InputError(f"method must be 'viewpoint', 'mst' or 'up', not {method!r}")


def face_up(normals: np.ndarray) -> None:
    """In place: flips the rows of (N, 3) `normals` whose z is negative (NaN rows stay)."""
    normals[normals[:, 2] < 0] *= -1


def _viewpoints(viewpoint: object, n: int) -> np.ndarray:
    """(3,) or (n, 3) finite float64 sensor positions; InputError otherwise."""
    if viewpoint is None or np.ndim(viewpoint) != 2:  # type: ignore[arg-type]
        return as_viewpoint(viewpoint)
    positions = as_real(viewpoint, "viewpoint")
    if positions.shape != (n, 3):
        raise InputError(f"per-point viewpoints must have shape ({n}, 3), got {positions.shape}")
    bad = ~np.isfinite(positions).all(axis=1)
    if bad.any():
        raise InputError(f"viewpoints of {int(bad.sum())} points are NaN or infinite (first: "
                         f"row {int(np.flatnonzero(bad)[0])})")
    return positions


def _orient_towards(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> None:
    """In place: flips rows of (N, 3) float32 `normals` whose dot with (viewpoint - p) is < 0;
    `viewpoint` is (3,) or (N, 3)."""
    step = 1 << 20  # bounds the float64 temporaries
    for start in range(0, len(points), step):
        here = viewpoint[start:start + step] if viewpoint.ndim == 2 else viewpoint
        to_view = here - points[start:start + step]
        block = normals[start:start + step]
        block[np.einsum("ij,ij->i", block, to_view) < 0] *= -1


def _orient_mst(points: np.ndarray, normals: np.ndarray, k: int, threads: int | None) -> None:
    """In place: Hoppe-style orientation of (N, 3) float32 `normals` (finite rows only)."""
    from scipy.sparse import coo_matrix, csr_matrix
    from scipy.sparse.csgraph import (
        breadth_first_order,
        connected_components,
        minimum_spanning_tree,
    )

    valid = np.flatnonzero(np.isfinite(normals).all(axis=1))
    n = valid.size
    if n == 0:
        return
    pts = points[valid]
    nrm = normals[valid]
    unit = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)

    # Symmetric kNN graph: a directed CSR matrix read as undirected by scipy (an edge present in
    # either direction connects i and j). One row per point, so no duplicates within a row.
    kk = min(k, n - 1)
    if kk > 0:
        neighbours, weights = _knn_graph(Cloud(pts, threads=threads), unit, kk)
        indptr = np.arange(0, n * kk + 1, kk, dtype=neighbours.dtype)
        graph = csr_matrix((weights.ravel(), neighbours.ravel(), indptr), shape=(n, n))
        del neighbours, weights
        tree = minimum_spanning_tree(graph).tocoo()
        del graph
        n_comp, labels = connected_components(tree, directed=False)
    else:
        tree = coo_matrix((n, n), dtype=np.float64)
        n_comp, labels = 1, np.zeros(n, dtype=np.int32)

    seeds, seed_sign = _seeds(pts, unit, labels, n_comp)

    # A virtual root (node n) joined to every seed makes the forest one tree: a single BFS.
    rows = np.concatenate([tree.row, np.full(n_comp, n)])
    cols = np.concatenate([tree.col, seeds])
    data = np.ones(rows.size, dtype=np.float32)
    rooted = csr_matrix((data, (rows, cols)), shape=(n + 1, n + 1))
    del tree, rows, cols, data
    _, parent = breadth_first_order(rooted, n, directed=False, return_predecessors=True)
    del rooted
    parent = parent.astype(np.int64)
    parent[n] = n

    # Sign of each node relative to its parent, then the product along the path to the root by
    # pointer jumping (O(N log depth), vectorised) instead of a Python loop over the tree.
    sign = np.ones(n + 1, dtype=np.int8)
    inner = parent[:n] != n
    child = np.flatnonzero(inner)
    dots = np.einsum("ij,ij->i", unit[child], unit[parent[child]])
    sign[child[dots < 0]] = -1
    sign[seeds] = seed_sign
    while True:
        grand = parent[parent]
        if np.array_equal(grand, parent):
            break
        sign *= sign[parent]
        parent = grand
    normals[valid] = nrm * sign[:n, None].astype(np.float32)


def _knn_graph(cloud: Cloud, unit: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) neighbours (int32 when N allows; the point itself left out) and float32 weights
    1 - |n_i . n_j| + floor, computed in blocks of rows to bound the temporaries."""
    n = len(unit)
    neighbours = np.empty((n, k), dtype=np.int32 if n < 2**31 else np.int64)
    weights = np.empty((n, k), dtype=np.float32)
    step = max(1, (1 << 20) // (k + 1))
    for start in range(0, n, step):
        rows = np.arange(start, min(n, start + step))
        nb, _ = cloud.knn(rows, k + 1)
        # Nearest first, so column 0 is the point itself (or a coincident point of lower index).
        own = nb[:, 0] == rows
        nb = np.where(own[:, None], nb[:, 1:], nb[:, :-1])
        dots = np.einsum("ij,ikj->ik", unit[rows], unit[nb])
        neighbours[rows] = nb
        weights[rows] = np.clip(1.0 - np.abs(dots), 0.0, 1.0) + _WEIGHT_FLOOR
    return neighbours, weights


def _seeds(
    pts: np.ndarray, unit: np.ndarray, labels: np.ndarray, n_comp: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per component: the seed index (farthest from the centroid) and its sign (+1 / -1)."""
    counts = np.bincount(labels, minlength=n_comp).astype(np.float64)
    centroid = np.stack(
        [np.bincount(labels, weights=pts[:, a], minlength=n_comp) for a in range(3)], axis=1
    ) / counts[:, None]
    radial = pts - centroid[labels]
    dist2 = np.einsum("ij,ij->i", radial, radial)
    order = np.lexsort((-dist2, labels))  # by component, farthest first
    first = np.flatnonzero(np.r_[True, labels[order][1:] != labels[order][:-1]])
    seeds = order[first]
    r = radial[seeds]
    r_len = np.sqrt(dist2[seeds])
    cos = np.einsum("ij,ij->i", unit[seeds].astype(np.float64), r) / np.maximum(r_len, 1e-300)
    use_radial = np.abs(cos) >= _RADIAL_MIN_COS
    sign = np.where(use_radial, np.where(cos < 0, -1, 1), np.where(unit[seeds, 2] < 0, -1, 1))
    return seeds.astype(np.int64), sign.astype(np.int8)
