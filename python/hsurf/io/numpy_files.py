"""NumPy .npy: an (N, >=3) array, or a structured array with fields x, y, z.

Reading: columns 3..5 of a plain array become ``"normals"`` when they are unit vectors (or the
array has no rows), other columns ``column_<i>``; a structured array's fields nx, ny, nz
become ``"normals"`` and its other numeric or bool fields attributes of the same name ((N,)
or, for a field of shape (k,), (N, k), in native byte order; fields of other kinds, such as
strings, are left out).
Writing: (N, 3) float64, or (N, 6) float64 with the normals in columns 3..5 (other
attributes are not written).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PointCloudFileError
from ._common import NORMALS, Attributes, attribute_names, normals_to_write, split_table


def _scalar(data: np.ndarray, name: str) -> bool:
    """True for a field of one real number per record."""
    field = data.dtype[name]
    return field.shape == () and field.kind in "biuf"


def _read_structured(path: Path, data: np.ndarray) -> tuple[np.ndarray, Attributes]:
    names = data.dtype.names or ()
    if data.ndim != 1 or not {"x", "y", "z"} <= set(names):
        raise PointCloudFileError(
            f"{path}: a structured array needs shape (N,) and fields x, y, z; got shape "
            f"{data.shape} and fields {names}"
        )
    odd = [k for k in "xyz" if not _scalar(data, k)]
    if odd:
        raise PointCloudFileError(
            f"{path}: fields x, y, z must hold one real number each; "
            + ", ".join(f"{k} is {data.dtype[k]}" for k in odd)
        )
    points = np.column_stack([data[k].astype(np.float64) for k in "xyz"])
    attributes: Attributes = {}
    taken = {"x", "y", "z"}
    if all(k in names and _scalar(data, k) for k in ("nx", "ny", "nz")):
        attributes[NORMALS] = np.column_stack([data[k] for k in ("nx", "ny", "nz")]).astype(
            np.float32)
        taken |= {"nx", "ny", "nz"}
    renamed = attribute_names(list(names))
    for name in names:
        field = data.dtype[name]
        if (name not in taken and field.base.kind in "biuf" and len(field.shape) <= 1
                and 0 not in field.shape):
            values = np.ascontiguousarray(data[name])
            # native byte order
            attributes[renamed[name]] = values.astype(values.dtype.newbyteorder("="))
    return points, attributes


def read_npy(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and attributes."""
    with open(path, "rb") as handle:
        magic = handle.read(6)
    if magic != b"\x93NUMPY":  # np.load would call any other file pickled data
        raise PointCloudFileError(f"{path}: not a NumPy .npy file (it does not start with "
                                  "the .npy signature)")
    data = np.load(path, allow_pickle=False)
    if data.dtype.names is not None:
        return _read_structured(path, data)
    if data.ndim != 2 or data.shape[1] < 3 or data.dtype.kind not in "iuf":
        raise PointCloudFileError(
            f"{path}: expected a numeric (N, >=3) array, got shape {data.shape} dtype {data.dtype}"
        )
    return split_table(data, None)


def write_npy(
    path: Path, points: np.ndarray, normals: np.ndarray | None, attributes: Attributes
) -> None:
    """(N, 3) float64, or (N, 6) float64 with normals in columns 3..5."""
    array = np.asarray(points, dtype=np.float64)
    normals = normals_to_write(normals, attributes)
    if normals is not None:
        array = np.hstack([array, normals.astype(np.float64)])
    with open(path, "wb") as handle:
        np.save(handle, array)
