"""Raw float32 LiDAR scans (.bin): KITTI/Velodyne x, y, z, intensity, and other column counts.

A .bin file is headerless little-endian float32 with a fixed number of columns per point; the
count cannot be told from the file reliably (a size divisible by 16 may be divisible by 20 or
24 too), so it is an option: ``columns=4`` (default, KITTI/Velodyne: x y z intensity),
``columns=5`` (nuScenes: x y z intensity ring), ``columns=6`` (e.g. ScanNet x y z r g b).

Attribute names: 4 columns -> ``intensity``; 5 -> ``intensity``, ``ring``; other counts ->
``column_3`` ... For 4 and 5 columns (sensor-frame scans) the sensor origin (0, 0, 0) is
stated as ``"_viewpoint"``. Writing stores x, y, z and the same layout as float32: the
``column_<i>`` attributes when present, else ``intensity`` (zeros when absent) and ``ring``
when present. A .bin file cannot hold normals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError, PointCloudFileError
from ._common import VIEWPOINT, Attributes

DEFAULT_COLUMNS = 4
_NAMES = {4: ["intensity"], 5: ["intensity", "ring"]}


def column_names(columns: int) -> list[str]:
    """Attribute names of columns 3.. for a .bin file of `columns` float32 values per point."""
    return _NAMES.get(columns, [f"column_{i}" for i in range(3, columns)])


def read_bin(path: Path, columns: int = DEFAULT_COLUMNS) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and float32 (N,) attributes of a .bin scan of `columns` floats."""
    if isinstance(columns, bool) or not isinstance(columns, (int, np.integer)) or columns < 3:
        raise InputError(f"columns must be an integer >= 3, not {columns!r}")
    size = path.stat().st_size
    record = 4 * int(columns)
    if size % record:
        fits = [c for c in range(3, 9) if size % (4 * c) == 0]
        hint = (f"; its size fits {', '.join(map(str, fits))} columns" if fits
                else "; it is not a whole number of float32 rows for 3..8 columns")
        raise PointCloudFileError(
            f"{path}: {size} bytes is not a whole number of {columns}-column float32 rows "
            f"({record} bytes each), so the file is truncated or has another layout{hint} "
            "(choose with columns= / --bin-columns)"
        )
    data = np.fromfile(path, dtype="<f4").reshape(-1, int(columns))
    points = data[:, :3].astype(np.float64)
    attributes: Attributes = {
        name: np.ascontiguousarray(data[:, 3 + i]) for i, name in enumerate(column_names(columns))
    }
    if columns in _NAMES:
        attributes[VIEWPOINT] = np.zeros(3)
    return points, attributes


def write_bin(
    path: Path, points: np.ndarray, normals: np.ndarray | None, attributes: Attributes
) -> None:
    """x, y, z and the extra columns described in the module docstring, as float32 rows."""
    if normals is not None:
        from .formats import normal_outputs  # the registry imports this module

        raise PointCloudFileError(
            f"{path}: a .bin scan cannot store normals; write {normal_outputs()}")
    n = len(points)
    numbered = sorted(
        (int(k.split("_")[1]), k) for k in attributes
        if k.startswith("column_") and k.split("_")[1].isdigit()
    )
    if numbered:
        extra = [np.asarray(attributes[k]) for _, k in numbered]
    else:
        extra = [np.asarray(attributes.get("intensity", np.zeros(n)))]
        if "ring" in attributes:
            extra.append(np.asarray(attributes["ring"]))
    for column in extra:
        if column.shape != (n,):
            raise InputError(f"a .bin column must have shape ({n},), got {column.shape}")
    table = np.column_stack([points] + extra).astype("<f4")
    table.tofile(path)
