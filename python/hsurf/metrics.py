"""Accuracy measures for normals."""

from __future__ import annotations

import numpy as np


def angle_errors(estimated: np.ndarray, truth: np.ndarray, oriented: bool = False) -> np.ndarray:
    """Angles in degrees (N,) float64 between rows; unoriented (sign ignored) by default.

    NaN rows in `estimated` give NaN.
    """
    a = np.asarray(estimated, dtype=np.float64)
    b = np.asarray(truth, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cos = np.sum(a * b, axis=1)
    if not oriented:
        cos = np.abs(cos)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rmse(angles: np.ndarray) -> float:
    """Root mean square of angles, degrees (NaN entries count as 90 degrees)."""
    a = np.where(np.isnan(angles), 90.0, angles)
    return float(np.sqrt(np.mean(a**2)))


def pgp(angles: np.ndarray, thresholds=(5, 10, 15, 20, 25, 30)) -> dict[int, float]:
    """Percentage of good points: share (0-100) of angles below each threshold in degrees."""
    a = np.where(np.isnan(angles), 90.0, angles)
    return {int(t): float(100.0 * np.mean(a < t)) for t in thresholds}


def pgp_curve(angles: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Percentage of good points (0-100) at each threshold: (T,) float64 for (T,) degrees.

    A point is good when its angle is strictly below the threshold; NaN counts as 90 degrees.
    An empty `angles` gives NaN everywhere.
    """
    a = np.where(np.isnan(angles), 90.0, np.asarray(angles, dtype=np.float64))
    t = np.asarray(thresholds, dtype=np.float64)
    if a.size == 0:
        return np.full(t.shape, np.nan)
    ordered = np.sort(a)
    return 100.0 * np.searchsorted(ordered, t, side="left") / a.size


def pgp_auc(thresholds: np.ndarray, curve: np.ndarray) -> float:
    """Normalised area (0-1) under a PGP curve (percent vs degrees) over its threshold range."""
    t = np.asarray(thresholds, dtype=np.float64)
    c = np.asarray(curve, dtype=np.float64) / 100.0
    if t.ndim != 1 or t.size < 2 or c.shape != t.shape or not float(t[-1] - t[0]) > 0:
        raise ValueError("thresholds must be a 1-D array spanning a positive range, with one "
                         "curve value each")
    span = float(t[-1] - t[0])
    return float(np.sum((c[1:] + c[:-1]) * np.diff(t)) / 2.0 / span)
