"""Straightforward numpy/scipy references the native core is checked against."""

from __future__ import annotations

import numpy as np


def reference_patch(points: np.ndarray, neighbors: np.ndarray, query: int):
    """Patch of `query` from its neighbour indices, by the documented formula.

    Returns (patch (P, 3), rotation (3, 3), scale) in float64.
    """
    rel = points[neighbors] - points[query]
    scale = np.linalg.norm(rel, axis=1).max()
    rel = rel / scale
    centred = rel - rel.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)  # ascending
    axes = vecs[:, ::-1].copy()
    for a in range(2):
        if axes[np.argmax(np.abs(axes[:, a])), a] < 0:
            axes[:, a] *= -1
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return rel @ axes, axes, scale


def pca_normals(points: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Smallest-eigenvalue eigenvector of each neighbourhood's covariance, (B, 3)."""
    nb = points[neighbors]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("bpi,bpj->bij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def angle_deg(a: np.ndarray, b: np.ndarray, oriented: bool = False) -> np.ndarray:
    """(N,) angles in degrees between the rows of a and b (N, 3); unoriented unless `oriented`.

    Computed in float64 as atan2(|a x b|, a . b), which resolves small angles (an arccos of a
    dot product does not); a zero or NaN row gives NaN, so a check on the angles fails.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    sines = np.linalg.norm(np.cross(a, b), axis=-1)
    cosines = np.einsum("...i,...i->...", a, b)
    if not oriented:
        cosines = np.abs(cosines)
    angles = np.degrees(np.arctan2(sines, cosines))
    degenerate = (np.linalg.norm(a, axis=-1) == 0) | (np.linalg.norm(b, axis=-1) == 0)
    return np.where(degenerate, np.nan, angles)
