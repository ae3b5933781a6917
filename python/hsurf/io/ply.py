"""PLY (ascii, binary little- and big-endian) through the ``plyfile`` library.

Reading takes the ``vertex`` element: x, y, z as float64 points, nx, ny, nz as ``"normals"``,
every other scalar property as an attribute of its own name and type (list properties and
other elements, such as faces, are ignored). Writing gives a ``vertex`` element with x, y, z
(float when that is lossless, else double), float nx, ny, nz, and one property per attribute
((N, k) attributes as ``name_0`` ... ``name_{k-1}``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PointCloudFileError
from ._common import (
    NORMALS,
    Attributes,
    attribute_names,
    float32_lossless,
    normals_to_write,
    point_attributes,
    unique_name,
)

_COORDS = ("x", "y", "z")
_NORMALS = ("nx", "ny", "nz")
#: numpy dtypes PLY can store; others are converted (see _storable).
_PLY_KINDS = {np.dtype(t) for t in ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")}


def read_ply(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and attributes from the vertex element."""
    import plyfile

    try:
        ply = plyfile.PlyData.read(str(path))
    except plyfile.PlyParseError as exc:
        raise PointCloudFileError(f"{path}: not a valid PLY file: {exc}") from exc
    names = [element.name for element in ply.elements]
    if "vertex" not in names:
        raise PointCloudFileError(f"{path}: no 'vertex' element (elements: {names})")
    vertex = ply["vertex"]
    scalars = [p.name for p in vertex.properties if not isinstance(p, plyfile.PlyListProperty)]
    missing = [c for c in _COORDS if c not in scalars]
    if missing:
        raise PointCloudFileError(f"{path}: the vertex element lacks {', '.join(missing)}")
    data = vertex.data
    points = np.column_stack([data[c].astype(np.float64) for c in _COORDS])
    attributes: Attributes = {}
    if all(n in scalars for n in _NORMALS):
        attributes[NORMALS] = np.column_stack([data[n] for n in _NORMALS]).astype(np.float32)
    renamed = attribute_names(list(scalars))
    for name in scalars:
        if name in _COORDS or (NORMALS in attributes and name in _NORMALS):
            continue
        column = data[name]
        attributes[renamed[name]] = column.astype(column.dtype.newbyteorder("="))
    return points, attributes


def _storable(array: np.ndarray) -> np.ndarray:
    """`array` in a dtype PLY has: bool -> uchar, 64-bit integers -> 32-bit when the values fit
    (else double), float16 -> float."""
    if array.dtype in _PLY_KINDS:
        return array
    if array.dtype.kind == "b":
        return array.astype(np.uint8)
    if array.dtype.kind in "iu":
        small = np.dtype(f"{array.dtype.kind}4")
        info = np.iinfo(small)
        if array.size == 0 or (array.min() >= info.min and array.max() <= info.max):
            return array.astype(small)
        return array.astype(np.float64)
    return array.astype(np.float32 if array.dtype.itemsize <= 4 else np.float64)


def write_ply(
    path: Path,
    points: np.ndarray,
    normals: np.ndarray | None,
    attributes: Attributes,
    ascii: bool = False,
) -> None:
    """Binary little-endian PLY (text PLY with ``ascii=True``)."""
    import plyfile

    coord_type = np.float32 if float32_lossless(points) else np.float64
    columns: list[tuple[str, np.ndarray]] = [
        (c, points[:, i].astype(coord_type)) for i, c in enumerate(_COORDS)
    ]
    normals = normals_to_write(normals, attributes)
    if normals is not None:
        columns += [(n, normals[:, i]) for i, n in enumerate(_NORMALS)]
    taken = {name for name, _ in columns}
    for name, array in point_attributes(attributes, len(points)):
        parts = [(name, array)] if array.ndim == 1 else [
            (f"{name}_{j}", array[:, j]) for j in range(array.shape[1])
        ]
        for part_name, part in parts:
            columns.append((unique_name(part_name, taken), _storable(part)))
    vertex = np.empty(len(points), dtype=[(name, col.dtype) for name, col in columns])
    for name, col in columns:
        vertex[name] = col
    element = plyfile.PlyElement.describe(vertex, "vertex")
    plyfile.PlyData([element], text=ascii, byte_order="<",
                    comments=["written by hsurf"]).write(str(path))
