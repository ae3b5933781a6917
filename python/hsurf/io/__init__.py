"""Reading and writing point-cloud files, chosen by extension.

Formats: ``.xyz``/``.txt``/``.pts``/``.csv`` (text tables), ``.ply`` (plyfile), ``.las``/``.laz``
(laspy + lazrs), ``.pcd`` (ascii, binary, binary_compressed), ``.npy``, ``.bin`` (raw float32
LiDAR scans: KITTI/Velodyne x y z intensity by default), ``.e57`` (pye57, optional). The
attribute conventions are in :mod:`hsurf.io._common`; each format's module documents what it
reads and writes, and :mod:`hsurf.io.colours` how colours change convention between formats.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, PointCloudFileError
from . import colours
from ._common import NORMALS, READ_ERRORS, VIEWPOINT, Attributes
from .atomic import atomic_output, check_destination
from .formats import FORMATS, Format, format_for, normal_outputs
from .las import SOURCE as LAS_SOURCE
from .las import LasSource

__all__ = [
    "FORMATS",
    "LAS_SOURCE",
    "NORMALS",
    "VIEWPOINT",
    "Attributes",
    "Format",
    "LasSource",
    "PointCloudFileError",
    "atomic_output",
    "check_output",
    "format_for",
    "read",
    "write",
]

#: Errors of parsers and libraries that mean "this file is not what its extension says".


def read(
    path: str | os.PathLike[str], columns: int | None = None
) -> tuple[np.ndarray, Attributes]:
    """Reads a point cloud.

    Args:
        path: the file; the extension selects the format.
        columns: float32 values per point of a ``.bin`` scan (default 4, KITTI/Velodyne x y z
            intensity; 5 for nuScenes x y z intensity ring). Ignored for other formats.
    Returns:
        points (N, 3) float64 (LAS: the scaled coordinates at full precision) and attributes:
        per-point arrays (N,) or (N, k) under the file's field names, ``"normals"`` (N, 3)
        float32 when the file has normals, and reserved metadata under names starting with
        ``_`` (``"_las"``: what a LAS write needs to keep every dimension and header field).
    Raises:
        PointCloudFileError: missing, empty, unreadable, truncated or malformed file (e.g. a
            header that declares more points than the data holds), or an unknown extension.
    """
    path = Path(path)
    if not path.exists():
        raise PointCloudFileError(f"{path}: no such file")
    if not path.is_file():
        raise PointCloudFileError(f"{path}: not a regular file")
    fmt = format_for(path)
    try:
        if path.stat().st_size == 0:
            raise PointCloudFileError(f"{path}: the file is empty (0 bytes)")
        options = {"columns": columns} if columns is not None and "columns" in fmt.read_options \
            else {}
        points, attributes = fmt.reader(path, **options)  # type: ignore[misc]
    except (PointCloudFileError, InputError) as exc:
        if str(path) in str(exc):
            raise
        raise type(exc)(f"{path}: {exc}") from exc  # every message names its file
    except MemoryError as exc:
        raise PointCloudFileError(
            f"{path}: not enough memory to read it as {fmt.name} (does its header declare "
            "more points than it holds?)"
        ) from exc
    except READ_ERRORS as exc:
        raise PointCloudFileError(
            f"{path}: cannot read as {fmt.name}: {type(exc).__name__}: {exc}"
        ) from exc
    return points, attributes


def check_output(path: str | os.PathLike[str], normals: bool = True) -> Format:
    """Checks before any work that `path` can be written: known extension, an existing folder
    where a file can be created, and (with `normals`) a format that stores normals. Returns the
    format; raises PointCloudFileError otherwise."""
    path = Path(path)
    fmt = format_for(path, writing=True, normals=normals)
    check_destination(path)
    if normals and not fmt.stores_normals:
        raise PointCloudFileError(
            f"{path}: {fmt.name} files ({', '.join(fmt.suffixes)}) cannot store normals; write "
            f"{normal_outputs()}"
        )
    if fmt.check_writer is not None:
        fmt.check_writer(path)
    return fmt


def write(
    path: str | os.PathLike[str],
    points: np.ndarray,
    normals: np.ndarray | None = None,
    attributes: Attributes | None = None,
    **options: Any,
) -> None:
    """Writes points, optional normals and attributes atomically (no partial file, ever).

    Args:
        path: the file; the extension selects the format.
        points: (N, 3) coordinates, any real dtype (stored at full float64 precision where the
            format allows it; LAS: quantised with the source's or a chosen scale and offset).
        normals: optional (N, 3) normals (stored as float32); None stores
            ``attributes["normals"]`` if present.
        attributes: per-point arrays and metadata as returned by :func:`read`; colours are
            converted to the format's convention where that is lossless
            (:mod:`hsurf.io.colours`).
        options: format options: PLY ``ascii=True``; PCD ``encoding="binary" | "ascii" |
            "binary_compressed"``; LAS ``compress=`` (default: by suffix .laz).
    Raises:
        InputError: bad shapes or values (e.g. NaN coordinates for LAS).
        PointCloudFileError: unknown extension, missing folder, or a failed write.
    """
    path = Path(path)
    fmt = format_for(path, writing=True)
    unknown = set(options) - set(fmt.write_options)
    if unknown:
        raise InputError(f"{fmt.name} files take no option(s) {', '.join(sorted(unknown))}")
    if fmt.name == "LAS":
        options.setdefault("compress", path.suffix.lower() == ".laz")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "iuf":
        raise InputError(f"points must be a real (N, 3) array, got shape {points.shape} "
                         f"dtype {points.dtype}")
    if points.dtype.kind != "f":
        points = points.astype(np.float64)
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != points.shape:
            raise InputError(f"normals must have shape {points.shape}, got {normals.shape}")
    if normals is not None and not fmt.stores_normals:
        raise PointCloudFileError(
            f"{path}: {fmt.name} files cannot store normals; write {normal_outputs()}"
        )
    attributes = dict(attributes or {})
    if NORMALS in attributes and np.shape(attributes[NORMALS]) != points.shape:
        if normals is not None:
            del attributes[NORMALS]
        else:
            raise InputError(f"attributes['normals'] must have shape {points.shape}")
    attributes = colours.for_format(fmt.name, attributes, len(points))
    with atomic_output(path) as tmp:
        try:
            fmt.writer(tmp, points, normals, attributes, **options)  # type: ignore[misc]
        except (PointCloudFileError, InputError):
            raise
        except OSError as exc:
            raise PointCloudFileError(f"{path}: writing failed: {exc}") from exc
        except (ValueError, TypeError, RuntimeError) as exc:
            raise PointCloudFileError(
                f"{path}: cannot write as {fmt.name}: {type(exc).__name__}: {exc}"
            ) from exc
