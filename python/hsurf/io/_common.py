"""Helpers shared by the format modules: attribute conventions, precision checks, text columns.

Attribute conventions (every reader and writer follows them):

- ``"normals"``: (N, 3) float32 normals the file carries (PLY nx/ny/nz, PCD normal_x/y/z, LAS
  NormalX/Y/Z, columns 3..5 of a text or .npy table when they are unit vectors). A writer
  stores the `normals` argument, or this attribute when the argument is None.
- Other names without a leading underscore: per-point arrays, (N,) or (N, k), under the
  file's own field names (``intensity``, ``red``, ``classification``, ``curvature``, ...; a
  field whose name starts with an underscore gets the prefix ``field``: ``field_hidden``).
- Names with a leading underscore are reserved metadata, not per-point arrays: ``"_las"`` (a
  :class:`hsurf.io.las.LasSource`), ``"_viewpoint"`` ((3,) float64 sensor position stated by
  the file), ``"_scan_origins"`` ((S, 3) float64 scanner positions of an E57 file of several
  scans, indexed by its per-point ``"scan"``), ``"_intensity_limits"`` ((2,) float64: the
  ``intensity`` values meaning none and full return strength, from an E57 file),
  ``"_pcd_viewpoint"`` and ``"_pcd_size"`` (PCD header values).
"""

from __future__ import annotations

import math
import struct
import tokenize
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, PointCloudFileError

#: What a reader of a damaged file can raise, beside PointCloudFileError: reported as
#: PointCloudFileError naming the file (OverflowError: values or counts beyond their type;
#: TokenError and SyntaxError: a garbled .npy header; RuntimeError: the LAZ decoder).
READ_ERRORS = (OSError, ValueError, EOFError, KeyError, IndexError, OverflowError, struct.error,
               RuntimeError, SyntaxError, tokenize.TokenError)

#: name -> per-point array, or reserved metadata under names starting with "_".
Attributes = dict[str, Any]

NORMALS = "normals"
VIEWPOINT = "_viewpoint"
#: (2,) float64: the `intensity` values that mean none and full return strength (E57's
#: ``intensityLimits``); LAS output normalises intensity over them to 0..65535.
INTENSITY_LIMITS = "_intensity_limits"

#: Tolerance on |n| - 1 for table columns 3..5 to count as normals.
_UNIT_TOLERANCE = 1e-3


def intensity_limits(attributes: Attributes) -> tuple[float, float] | None:
    """``attributes[INTENSITY_LIMITS]`` as (low, high), None when absent; InputError unless
    two finite numbers with low < high."""
    limits = attributes.get(INTENSITY_LIMITS)
    if limits is None:
        return None
    try:
        low, high = (float(v) for v in np.asarray(limits, dtype=np.float64).reshape(-1))
    except (TypeError, ValueError):
        raise InputError(f"attributes[{INTENSITY_LIMITS!r}] must be two numbers (none, full), "
                         f"got {limits!r}") from None
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise InputError(f"attributes[{INTENSITY_LIMITS!r}] must be finite with none < full, "
                         f"got {low!r}, {high!r}")
    return low, high


def is_reserved(name: str) -> bool:
    """True for metadata keys (leading underscore), which are not per-point arrays."""
    return name.startswith("_")


def unique_name(name: str, taken: set[str], limit: int | None = None,
                clean: bool = True) -> str:
    """`name` as a field name every format can hold, added to `taken`: printable ASCII
    without spaces (other characters become "_"; unless not `clean`), at most `limit`
    characters, and a suffix _2, _3, ... where it would repeat a name in `taken` (no
    attribute is dropped or clashes)."""
    if clean:
        name = "".join(c if c.isascii() and c.isprintable() and not c.isspace() else "_"
                       for c in name) or "_"
    base = name[:limit] if limit else name
    candidate, k = base, 2
    while candidate in taken:
        suffix = f"_{k}"
        candidate = (base[:limit - len(suffix)] if limit else base) + suffix
        k += 1
    taken.add(candidate)
    return candidate


#: What a file's own field named with a leading underscore is called among the attributes.
FIELD_PREFIX = "field"


def attribute_names(names: list[str]) -> dict[str, str]:
    """The attribute name of each of a file's field names (in order; a name given twice maps
    its last occurrence): its own, except that one starting with an underscore, hsurf's
    metadata namespace, gets the prefix ``field`` (``_hidden`` -> ``field_hidden``), and a
    name taken already (``_h`` beside a real ``field_h``) a suffix _2, _3, ... Names without
    an underscore keep theirs first, so no field is lost or renamed into another."""
    return dict(zip(names, attribute_list(names), strict=True))


def attribute_list(names: list[str]) -> list[str]:
    """:func:`attribute_names` as a list, one per position (a header naming a column twice
    gets two attributes: ``a`` and ``a_2``)."""
    taken: set[str] = set()
    out: list[str | None] = [None] * len(names)
    for i, name in enumerate(names):
        if not name.startswith("_") and name not in taken:
            out[i] = name
            taken.add(name)
    for i, name in enumerate(names):
        if out[i] is None:
            base = FIELD_PREFIX + name if name.startswith("_") else name
            out[i] = unique_name(base, taken, clean=False)
    return [name for name in out if name is not None]


def normals_to_write(normals: np.ndarray | None, attributes: Attributes) -> np.ndarray | None:
    """The (N, 3) float32 normals a writer stores: the argument, else ``attributes["normals"]``."""
    chosen = normals if normals is not None else attributes.get(NORMALS)
    if chosen is None:
        return None
    return np.ascontiguousarray(chosen, dtype=np.float32)


def point_attributes(attributes: Attributes, count: int) -> Iterator[tuple[str, np.ndarray]]:
    """Per-point arrays other than normals, in dict order, checked to have `count` rows.

    Yields (name, array) with array (count,) or (count, k) of a numeric or bool dtype.
    Raises InputError for an attribute of another length or a non-numeric dtype.
    """
    for name, value in attributes.items():
        if is_reserved(name) or name == NORMALS:
            continue
        array = np.asarray(value)
        if array.ndim not in (1, 2) or array.shape[0] != count:
            raise InputError(
                f"attribute {name!r} must have {count} rows (one per point), got shape "
                f"{array.shape}"
            )
        if array.dtype.kind not in "biuf":
            raise InputError(f"attribute {name!r} must be numeric, got dtype {array.dtype}")
        yield name, array


def float32_lossless(array: np.ndarray) -> bool:
    """True when every value of `array` is exactly representable as float32 (NaN allowed)."""
    if array.dtype == np.float32:
        return True
    with np.errstate(over="ignore", invalid="ignore"):
        narrowed = array.astype(np.float32).astype(array.dtype)
    return bool(np.all((narrowed == array) | (np.isnan(narrowed) & np.isnan(array))))


def looks_like_normals(columns: np.ndarray) -> bool:
    """True when the (N, 3) columns are unit vectors (rows of NaN allowed, one unit row needed)."""
    finite = np.isfinite(columns).all(axis=1)
    if not finite.any() or not (finite | np.isnan(columns).all(axis=1)).all():
        return False
    length = np.linalg.norm(columns[finite], axis=1)
    return bool(np.all(np.abs(length - 1.0) < _UNIT_TOLERANCE))


def split_table(data: np.ndarray, names: list[str] | None = None) -> tuple[np.ndarray, Attributes]:
    """Splits an (N, C >= 3) table into (N, 3) float64 points and attributes.

    Columns 3..5 become ``"normals"`` when they are unit vectors (or named nx ny nz, or the
    table has no rows: an empty cloud with normals, as hsurf writes it); the other columns
    become attributes named after `names` (one per column) or ``column_<index>``.
    """
    points = np.ascontiguousarray(data[:, :3], dtype=np.float64)
    attributes: Attributes = {}
    columns = data.shape[1]
    renamed = None if names is None else attribute_list(list(names))
    start = 3
    named_normals = names is not None and [n.lower() for n in names[3:6]] == ["nx", "ny", "nz"]
    if columns >= 6 and (named_normals or not len(data) or looks_like_normals(data[:, 3:6])):
        attributes[NORMALS] = np.ascontiguousarray(data[:, 3:6], dtype=np.float32)
        start = 6
    for i in range(start, columns):
        name = renamed[i] if renamed is not None else f"column_{i}"
        attributes[name] = np.ascontiguousarray(data[:, i])
    return points, attributes


def text_column(values: np.ndarray) -> list[str]:
    """Each value of the (N,) array as the shortest text that reads back exactly (float32
    values as float32), integers as integers."""
    if values.dtype.kind == "f" and values.dtype.itemsize >= 8:
        return [repr(v) for v in values.astype(np.float64).tolist()]
    if values.dtype.kind == "f":
        return values.astype(np.float32).astype(str).tolist()
    if values.dtype.kind == "b":
        values = values.astype(np.uint8)
    return values.astype(str).tolist()


def text_rows(columns: list[np.ndarray]) -> Iterator[str]:
    """Lines (with newline) of space-separated exact values; each column (N,) of any dtype."""
    texts = [text_column(c) for c in columns]
    for row in zip(*texts, strict=True):
        yield " ".join(row) + "\n"


def empty_file_error(path: Path) -> PointCloudFileError:
    return PointCloudFileError(f"{path}: the file is empty (0 bytes)")
