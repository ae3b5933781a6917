"""Open3D interoperability (optional: ``pip install open3d``; hsurf does not depend on it).

``Engine.estimate`` and ``hsurf.estimate_normals`` already accept an
``open3d.geometry.PointCloud`` (anything with ``.points``). These helpers convert both ways
and return a PointCloud with hsurf's normals.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import InputError, MissingDependencyError


def _open3d() -> Any:
    try:
        import open3d
    except ImportError as exc:  # also a missing system library of the wheel (e.g. libusb)
        raise MissingDependencyError(
            f"Open3D is not available ({exc}); install it with 'pip install open3d' "
            "(or open3d-cpu)"
        ) from exc
    except OSError as exc:
        raise MissingDependencyError(f"Open3D failed to load ({exc})") from exc
    return open3d


def to_open3d(
    points: np.ndarray, normals: np.ndarray | None = None, colors: np.ndarray | None = None
) -> Any:
    """An ``open3d.geometry.PointCloud`` of (N, 3) points, optional (N, 3) normals and (N, 3)
    colours in [0, 1] (all stored by Open3D as float64)."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {array.shape}")
    extra: dict[str, np.ndarray] = {}
    for name, values in (("normals", normals), ("colors", colors)):
        if values is not None:
            extra[name] = np.asarray(values, dtype=np.float64)
            if extra[name].shape != array.shape:
                raise InputError(f"{name} must have shape {array.shape}, got "
                                 f"{extra[name].shape}")
    o3d = _open3d()
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.ascontiguousarray(array))
    for name, values in extra.items():
        setattr(cloud, name, o3d.utility.Vector3dVector(np.ascontiguousarray(values)))
    return cloud


def from_open3d(cloud: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Points (N, 3) float64 and attributes of an Open3D PointCloud, like :func:`hsurf.read`:
    ``"normals"`` (N, 3) float32 and ``"colors"`` (N, 3) float64 in [0, 1] when it has them."""
    if not hasattr(cloud, "points"):
        raise InputError(f"expected an open3d.geometry.PointCloud, got {type(cloud).__name__}")
    points = np.asarray(cloud.points, dtype=np.float64).reshape(-1, 3).copy()
    attributes: dict[str, np.ndarray] = {}
    if getattr(cloud, "has_normals", lambda: False)():
        attributes["normals"] = np.asarray(cloud.normals, dtype=np.float32).reshape(-1, 3)
    if getattr(cloud, "has_colors", lambda: False)():
        attributes["colors"] = np.asarray(cloud.colors, dtype=np.float64).reshape(-1, 3).copy()
    return points, attributes


def estimate_open3d(cloud: Any, engine: Any = None, **engine_options: Any) -> Any:
    """A copy of the Open3D PointCloud `cloud` with hsurf normals (unoriented, unit length).

    Args:
        cloud: ``open3d.geometry.PointCloud``.
        engine: an :class:`hsurf.Engine` to use; None makes one with `engine_options`
            (``model=``, ``threads=``, ...).
    """
    from .engine import Engine

    o3d = _open3d()
    points, _ = from_open3d(cloud)
    engine = engine if engine is not None else Engine(**engine_options)
    normals = engine.estimate(points)
    result = o3d.geometry.PointCloud(cloud)
    result.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    return result
