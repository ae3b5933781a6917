"""PCD (Point Cloud Library) files, DATA ascii, binary and binary_compressed.

hsurf reads and writes PCD itself (the layout is small and fully specified) and uses the
``lzf`` codec of PyPI ``python-neo-lzf`` for binary_compressed. The header is checked against
the data: a header that declares more points than the data holds, inconsistent FIELDS / SIZE /
TYPE / COUNT, or WIDTH x HEIGHT != POINTS raise :class:`PointCloudFileError`.

Reading: x, y, z as float64 points, normal_x/y/z as ``"normals"``, every other field as an
attribute of its own name and type (COUNT k > 1 gives an (N, k) array; padding fields ``_``
are dropped). The VIEWPOINT is kept as ``"_pcd_viewpoint"`` (7 values) and its translation as
``"_viewpoint"``; WIDTH and HEIGHT as ``"_pcd_size"`` (organised clouds keep their grid when
written back with the same number of points).

Writing: x, y, z (F 4 when lossless, else F 8), normal_x/y/z F 4, then the attributes.
``encoding`` is ``"binary"`` (default), ``"ascii"`` or ``"binary_compressed"``. Packed colours
(``rgb``/``rgba``, F 4 or U 4) are written in ascii as the unsigned 32-bit integer, as PCL does.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import InputError, PointCloudFileError
from ._common import (
    NORMALS,
    VIEWPOINT,
    Attributes,
    attribute_names,
    float32_lossless,
    normals_to_write,
    point_attributes,
    text_rows,
    unique_name,
)

ENCODINGS = ("ascii", "binary", "binary_compressed")
_DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
_MAX_HEADER_LINES = 200
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("I", 8): "<i8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_NORMAL_FIELDS = ("normal_x", "normal_y", "normal_z")
_PACKED_COLOURS = ("rgb", "rgba")


@dataclass
class _Header:
    fields: list[str]
    dtypes: list[np.dtype]
    counts: list[int]
    width: int
    height: int
    points: int
    viewpoint: tuple[float, ...]
    data: str
    offset: int  #: byte offset of the data section

    @property
    def record(self) -> np.dtype:
        fields = zip(self.fields, self.dtypes, self.counts, strict=True)
        return np.dtype([(name, dt, (c,)) if c > 1 else (name, dt) for name, dt, c in fields])


def _numbers(path: Path, key: str, values: list[str], kind: type) -> list:
    try:
        return [kind(v) for v in values]
    except ValueError:
        raise PointCloudFileError(f"{path}: bad {key} values in the header: {values}") from None


def _parse_header(path: Path, handle: BinaryIO) -> _Header:
    entries: dict[str, list[str]] = {}
    for _ in range(_MAX_HEADER_LINES):
        raw = handle.readline()
        if not raw:
            break
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFileError(
                f"{path}: not a PCD file (binary bytes before the header's DATA line)"
            ) from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "DATA" not in entries:
        raise PointCloudFileError(f"{path}: not a PCD file (no DATA line in the header)")
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in entries:
            raise PointCloudFileError(f"{path}: the PCD header lacks {key}")
    fields = entries["FIELDS"]
    sizes = _numbers(path, "SIZE", entries["SIZE"], int)
    types = [t.upper() for t in entries["TYPE"]]
    counts = _numbers(path, "COUNT", entries.get("COUNT", ["1"] * len(fields)), int)
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or not fields:
        raise PointCloudFileError(
            f"{path}: FIELDS ({len(fields)}), SIZE ({len(sizes)}), TYPE ({len(types)}) and "
            f"COUNT ({len(counts)}) must name the same number of fields"
        )
    dtypes = []
    for name, size, kind, count in zip(fields, sizes, types, counts, strict=True):
        if (kind, size) not in _TYPES or count < 1:
            raise PointCloudFileError(
                f"{path}: field {name!r} has an unsupported TYPE {kind} SIZE {size} COUNT {count}"
            )
        dtypes.append(np.dtype(_TYPES[kind, size]))
    unique = [f"_pad{i}" if f == "_" else f for i, f in enumerate(fields)]
    if len(set(unique)) != len(unique):
        raise PointCloudFileError(f"{path}: repeated field names in FIELDS {fields}")
    width = _numbers(path, "WIDTH", entries["WIDTH"][:1], int)[0]
    height = _numbers(path, "HEIGHT", entries.get("HEIGHT", ["1"])[:1], int)[0]
    points = _numbers(path, "POINTS", entries.get("POINTS", [str(width * height)])[:1], int)[0]
    if min(width, height, points) < 0 or width * height != points:
        raise PointCloudFileError(
            f"{path}: WIDTH {width} x HEIGHT {height} does not equal POINTS {points}"
        )
    viewpoint = tuple(_numbers(path, "VIEWPOINT",
                               entries.get("VIEWPOINT", list(map(str, _DEFAULT_VIEWPOINT))),
                               float))
    if len(viewpoint) != 7:
        raise PointCloudFileError(f"{path}: VIEWPOINT needs 7 values, has {len(viewpoint)}")
    data = (entries["DATA"] or [""])[0].lower()
    if data not in ENCODINGS:
        raise PointCloudFileError(
            f"{path}: unknown DATA encoding {data!r} (expected one of {', '.join(ENCODINGS)})"
        )
    return _Header(unique, dtypes, counts, width, height, points, viewpoint, data,
                   handle.tell())


def _remaining(handle: BinaryIO) -> int:
    """Bytes left in the open file after the current position."""
    return os.fstat(handle.fileno()).st_size - handle.tell()


def _truncated(path: Path, header: _Header, have: int, need: int) -> PointCloudFileError:
    whole = have // header.record.itemsize
    return PointCloudFileError(
        f"{path}: truncated or lying header: it declares {header.points} points ({need} bytes "
        f"of {header.data} data) but the file holds {have} bytes ({whole} whole points)"
    )


def _read_binary(path: Path, handle: BinaryIO, header: _Header) -> np.ndarray:
    need = header.points * header.record.itemsize
    have = _remaining(handle)
    if have < need:
        raise _truncated(path, header, have, need)
    raw = handle.read(need)
    return np.frombuffer(raw, dtype=header.record, count=header.points)


def _read_compressed(path: Path, handle: BinaryIO, header: _Header) -> np.ndarray:
    import lzf

    record = header.record
    need = header.points * record.itemsize
    sizes = handle.read(8)
    if len(sizes) < 8:
        raise PointCloudFileError(f"{path}: truncated binary_compressed data (no size words)")
    compressed_size, size = struct.unpack("<II", sizes)
    if size != need:
        raise PointCloudFileError(
            f"{path}: the header declares {header.points} points ({need} bytes) but the "
            f"compressed block holds {size} bytes"
        )
    have = _remaining(handle)
    if have < compressed_size:
        raise PointCloudFileError(
            f"{path}: truncated binary_compressed data: {have} of {compressed_size} bytes"
        )
    block = handle.read(compressed_size)
    try:
        raw = lzf.decompress(block, size) if size else b""
    except ValueError as exc:
        raise PointCloudFileError(f"{path}: corrupt binary_compressed data: {exc}") from exc
    if raw is None or len(raw) != size:
        raise PointCloudFileError(f"{path}: corrupt binary_compressed data (wrong size)")
    out = np.empty(header.points, dtype=record)
    offset = 0
    for name, dt, count in zip(header.fields, header.dtypes, header.counts, strict=True):
        values = np.frombuffer(raw, dtype=dt, count=header.points * count, offset=offset)
        out[name] = values.reshape(header.points, count) if count > 1 else values
        offset += header.points * count * dt.itemsize
    return out


def _ascii_column(tokens: np.ndarray, name: str, dt: np.dtype) -> np.ndarray:
    """(N,) or (N, k) string tokens -> values of dtype `dt` (ValueError for bad text)."""
    if name in _PACKED_COLOURS and dt == np.float32 and bool(np.char.isdigit(tokens).all()):
        return tokens.astype(np.uint32).view(np.float32)
    if dt.kind == "f":
        return tokens.astype(dt)
    try:
        wide = tokens.astype(np.uint64 if dt.kind == "u" else np.int64)
    except OverflowError:  # e.g. "-1" in an unsigned field
        raise ValueError(f"values out of range for {dt}") from None
    info = np.iinfo(dt)
    if wide.size and (wide.min() < info.min or wide.max() > info.max):
        raise ValueError(f"values out of range for {dt}")
    return wide.astype(dt)


def _read_ascii(path: Path, handle: BinaryIO, header: _Header) -> np.ndarray:
    width = sum(header.counts)
    try:
        lines = handle.read().decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise PointCloudFileError(f"{path}: DATA ascii section is not text") from None
    rows = [line.split() for line in lines if line.strip()]
    if len(rows) < header.points:
        raise PointCloudFileError(
            f"{path}: truncated or lying header: it declares {header.points} points but the "
            f"ascii data has {len(rows)} lines"
        )
    rows = rows[: header.points]
    bad = next((i for i, row in enumerate(rows) if len(row) != width), None)
    if bad is not None:
        raise PointCloudFileError(
            f"{path}: data line {bad + 1} has {len(rows[bad])} values, the header needs {width}"
        )
    tokens = np.array(rows, dtype=str).reshape(header.points, width)
    out = np.empty(header.points, dtype=header.record)
    column = 0
    for name, dt, count in zip(header.fields, header.dtypes, header.counts, strict=True):
        part = tokens[:, column] if count == 1 else tokens[:, column:column + count]
        try:
            out[name] = _ascii_column(part, name, dt)
        except ValueError as exc:
            raise PointCloudFileError(f"{path}: bad values in field {name!r}: {exc}") from exc
        column += count
    return out


def read_pcd(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and attributes (see the module docstring)."""
    with open(path, "rb") as handle:
        header = _parse_header(path, handle)
        missing = [c for c in "xyz" if c not in header.fields]
        if missing:
            raise PointCloudFileError(f"{path}: FIELDS lacks {', '.join(missing)}")
        reader = {"ascii": _read_ascii, "binary": _read_binary,
                  "binary_compressed": _read_compressed}[header.data]
        data = reader(path, handle, header)
    points = np.column_stack([data[c].astype(np.float64) for c in "xyz"])
    attributes: Attributes = {}
    if all(f in header.fields for f in _NORMAL_FIELDS):
        attributes[NORMALS] = np.column_stack([data[f] for f in _NORMAL_FIELDS]).astype(
            np.float32)
    renamed = attribute_names(list(header.fields))
    for name in header.fields:
        if name in ("x", "y", "z") or name == "_" or name.startswith("_pad") or (
                NORMALS in attributes and name in _NORMAL_FIELDS):
            continue  # "_": PCL's padding
        column = data[name]
        attributes[renamed[name]] = column.astype(column.dtype.newbyteorder("="))
    attributes["_pcd_viewpoint"] = header.viewpoint
    attributes[VIEWPOINT] = np.array(header.viewpoint[:3], dtype=np.float64)
    attributes["_pcd_size"] = (header.width, header.height)
    return points, attributes


def _pcd_type(dt: np.dtype) -> tuple[str, int]:
    return {"f": "F", "i": "I", "u": "U"}[dt.kind], dt.itemsize


def _fields(points: np.ndarray, normals: np.ndarray | None,
            attributes: Attributes) -> list[tuple[str, np.ndarray]]:
    """(name, (N,) or (N, k) column) in file order, each of a dtype PCD has."""
    coord = np.float32 if float32_lossless(points) else np.float64
    fields = [(c, points[:, i].astype(coord)) for i, c in enumerate("xyz")]
    if normals is not None:
        fields += [(f, normals[:, i]) for i, f in enumerate(_NORMAL_FIELDS)]
    taken = {name for name, _ in fields}
    for name, array in point_attributes(attributes, len(points)):
        name = unique_name(name, taken)
        if array.dtype.kind == "b":
            array = array.astype(np.uint8)
        elif array.dtype.kind == "f" and array.dtype.itemsize not in (4, 8):
            array = array.astype(np.float32 if array.dtype.itemsize < 4 else np.float64)
        fields.append((name, array.astype(array.dtype.newbyteorder("<"))))
    return fields


def write_pcd(
    path: Path,
    points: np.ndarray,
    normals: np.ndarray | None,
    attributes: Attributes,
    encoding: str = "binary",
) -> None:
    """PCD v0.7 with DATA `encoding` ("binary", "ascii" or "binary_compressed")."""
    if encoding not in ENCODINGS:
        raise InputError(f"encoding must be one of {', '.join(ENCODINGS)}, not {encoding!r}")
    n = len(points)
    fields = _fields(points, normals_to_write(normals, attributes), attributes)
    counts = [1 if a.ndim == 1 else a.shape[1] for _, a in fields]
    types = [_pcd_type(a.dtype) for _, a in fields]
    width, height = attributes.get("_pcd_size", (n, 1))
    if width * height != n:
        width, height = n, 1
    viewpoint = attributes.get("_pcd_viewpoint", _DEFAULT_VIEWPOINT)
    header = "".join([
        "# .PCD v0.7 - Point Cloud Data file format (written by hsurf)\n",
        "VERSION 0.7\n",
        f"FIELDS {' '.join(name for name, _ in fields)}\n",
        f"SIZE {' '.join(str(size) for _, size in types)}\n",
        f"TYPE {' '.join(kind for kind, _ in types)}\n",
        f"COUNT {' '.join(map(str, counts))}\n",
        f"WIDTH {int(width)}\nHEIGHT {int(height)}\n",
        f"VIEWPOINT {' '.join(repr(float(v)) for v in viewpoint)}\n",
        f"POINTS {n}\nDATA {encoding}\n",
    ])
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        if encoding == "ascii":
            _write_ascii(handle, fields)
            return
        if encoding == "binary":
            record = np.empty(n, dtype=[(name, a.dtype, a.shape[1:]) for name, a in fields])
            for name, array in fields:
                record[name] = array
            handle.write(record.tobytes())
            return
        import lzf

        raw = b"".join(np.ascontiguousarray(a).tobytes() for _, a in fields)
        # LZF stores incompressible data as literal runs: at most 1 byte more per 32.
        block = lzf.compress(raw, len(raw) + len(raw) // 32 + 16) if raw else b""
        handle.write(struct.pack("<II", len(block), len(raw)))
        handle.write(block)


def _write_ascii(handle: BinaryIO, fields: list[tuple[str, np.ndarray]]) -> None:
    columns: list[np.ndarray] = []
    for name, array in fields:
        parts = [array] if array.ndim == 1 else [array[:, j] for j in range(array.shape[1])]
        for part in parts:
            if name in _PACKED_COLOURS and part.dtype == np.float32:
                part = part.view(np.uint32)
            columns.append(part)
    chunk = 200_000
    count = len(columns[0])
    for start in range(0, count, chunk):
        rows = text_rows([c[start:start + chunk] for c in columns])
        handle.write("".join(rows).encode("ascii"))
