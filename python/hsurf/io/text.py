"""Text tables: ``x y z [more columns]`` per line (.xyz, .txt, .pts, .csv).

Reading accepts whitespace-, comma- or semicolon-separated numbers, comment lines starting
with ``#`` or ``//``, a first line holding the point count (Leica .pts; checked against the
rows), and a first line of column names (``x y z nx ny nz intensity``, quoted or not, in any
order: the columns named x, y and z are the point; the other names become attribute names).
A UTF-8 byte-order mark is skipped.
Columns 3..5 become ``"normals"`` when named nx ny nz or when every row is a unit vector; the
other extra columns become attributes (``column_3``, ... without names).

Writing gives ``x y z`` or ``x y z nx ny nz`` per line with values that read back exactly
(shortest round-trip text; commas for .csv, a point-count first line for .pts; an empty cloud
gets a line of column names, so that it reads back as empty); other attributes are not
written (use .ply, .pcd, .las or .npy).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import PointCloudFileError
from ._common import Attributes, normals_to_write, split_table, text_rows

_HEAD_LINES = 64
_CHUNK = 200_000
_COMMENTS = ("#", "//")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _delimiter(line: str) -> str | None:
    """The line's separator: ';' or ',' when it has one (';' first: a ';' table may hold
    decimal commas), else None (whitespace)."""
    for candidate in (";", ","):
        if candidate in line:
            return candidate
    return None


def _layout(path: Path) -> tuple[int, str | None, list[str] | None, int | None]:
    """(lines to skip, delimiter, column names, declared point count) from the first lines."""
    with open(path, "rb") as handle:
        head = [handle.readline() for _ in range(_HEAD_LINES)]
    try:
        lines = [line.decode("utf-8-sig" if i == 0 else "utf-8") for i, line in enumerate(head)]
    except UnicodeDecodeError as exc:
        raise PointCloudFileError(f"{path}: not a text file ({exc})") from exc
    index = 0
    while index < len(lines) and (not lines[index].strip()
                                  or lines[index].lstrip().startswith(_COMMENTS)):
        index += 1
    if index == len(lines) or not lines[index]:
        return index, None, None, None
    first = lines[index]
    tokens = [t.strip().strip("\"'") for t in first.split(_delimiter(first))]
    names: list[str] | None = None
    count: int | None = None
    if len(tokens) == 1 and tokens[0].isdigit():
        count = int(tokens[0])
        index += 1
    elif tokens and not all(_is_number(t) for t in tokens):
        names = tokens
        index += 1
    # The rows' own separator decides (a header may be written with another one).
    rows_at = index
    while rows_at < len(lines) and lines[rows_at].lstrip().startswith(_COMMENTS):
        rows_at += 1
    row = lines[rows_at] if rows_at < len(lines) and lines[rows_at].strip() else first
    return index, _delimiter(row), names, count


def read_xyz(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and attributes (extra columns as float64 (N,) arrays)."""
    skip, delimiter, names, count = _layout(path)
    try:
        with warnings.catch_warnings():
            # A file of comments or a header only is an empty cloud, not a warning.
            warnings.filterwarnings("ignore", message="loadtxt: input contained no data")
            data = np.loadtxt(path, dtype=np.float64, comments=list(_COMMENTS),
                              delimiter=delimiter, encoding="utf-8-sig", skiprows=skip, ndmin=2)
    except ValueError as exc:
        hint = " (decimal commas are not read)" if delimiter == ";" and "," in str(exc) else ""
        raise PointCloudFileError(f"{path}: not a table of numbers: {exc}{hint}") from exc
    if data.size == 0:
        data = np.zeros((0, 3 if names is None else max(3, len(names))))
    if data.shape[1] < 3:
        raise PointCloudFileError(f"{path}: needs at least 3 columns (x y z), has {data.shape[1]}")
    if count is not None and count != len(data):
        raise PointCloudFileError(
            f"{path}: the first line declares {count} points but the file has {len(data)} rows"
        )
    if names is not None and len(names) != data.shape[1]:
        raise PointCloudFileError(
            f"{path}: the header names {len(names)} columns but the rows have {data.shape[1]}"
        )
    if names is not None:
        data, names = _xyz_first(path, data, names)
    return split_table(data, names)


def _xyz_first(path: Path, data: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """The table with the columns the header names x, y and z (any case) moved first, then
    nx, ny, nz when named, the others after them in file order (``time,x,y,z`` becomes
    ``x,y,z,time``)."""
    lowered = [name.lower() for name in names]
    if lowered[:3] == ["x", "y", "z"]:  # the usual layout: the first three, whatever follows
        return data, names
    if any(lowered.count(axis) != 1 for axis in "xyz"):
        raise PointCloudFileError(
            f"{path}: the header must name one x, one y and one z column, it names "
            f"{', '.join(names[:8])}{' ...' if len(names) > 8 else ''}")
    order = [lowered.index(axis) for axis in "xyz"]
    if all(lowered.count(axis) == 1 for axis in ("nx", "ny", "nz")):  # normals next
        order += [lowered.index(axis) for axis in ("nx", "ny", "nz")]
    order += [i for i in range(len(names)) if i not in order]
    return data[:, order], [names[i] for i in order]


def write_xyz(
    path: Path, points: np.ndarray, normals: np.ndarray | None, attributes: Attributes
) -> None:
    """``x y z [nx ny nz]`` per line (comma-separated for .csv, after a point-count line for
    .pts); coordinates and normals read back exactly."""
    normals = normals_to_write(normals, attributes)
    suffix = path.suffix.lower()
    with open(path, "w", encoding="ascii") as handle:
        if suffix == ".pts":
            handle.write(f"{len(points)}\n")
        elif len(points) == 0:  # a header, so that the file reads back as an empty cloud
            names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
            handle.write(("," if suffix == ".csv" else " ").join(names) + "\n")
        for start in range(0, len(points), _CHUNK):
            rows = slice(start, start + _CHUNK)
            # float64 text: float32 points read back (as float64) exactly too.
            columns = [np.asarray(points[rows, i], dtype=np.float64) for i in range(3)]
            if normals is not None:
                columns += [normals[rows, i] for i in range(3)]
            lines = text_rows(columns)
            if suffix == ".csv":
                lines = (line.replace(" ", ",") for line in lines)
            handle.writelines(lines)
