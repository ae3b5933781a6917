"""LAS and LAZ through ``laspy`` (LAZ with the ``lazrs`` backend).

Reading: points are the scaled coordinates ``X * scale + offset`` in float64 (full survey
precision); every other dimension becomes an attribute under laspy's name (``intensity``,
``return_number``, ``classification``, ``gps_time``, ``red``, extra-bytes names, ...); extra
dimensions NormalX, NormalY, NormalZ become ``"normals"``. The header and the raw point
record travel as a :class:`LasSource` under the reserved key ``"_las"``.

Writing with a ``"_las"`` source keeps the point format, version, scales, offsets, header
fields, VLRs and EVLRs and every dimension: the raw record is copied when the point count is
unchanged, then each attribute naming a dimension is stored (so edits are kept), then the
coordinates are quantised with the original scales and offsets (unchanged points come back
bit-exact; offsets move only if a coordinate no longer fits 32 bits). Normals go to float32
extra dimensions NormalX, NormalY, NormalZ (PDAL's names), added when absent.

Writing without a source makes a LAS 1.4 file, point format 7 when red, green and blue are
attributes (else 6), offsets at the whole-number floor of the centre and per-axis power-of-ten
scales as fine as 32-bit integers allow. Attributes naming a standard dimension are stored
there when their values fit it exactly; the others become extra dimensions (renamed
``<name>_extra`` when the name is a standard one). An ``intensity`` with stated limits
(``"_intensity_limits"``, from E57) is first normalised over them to 16 bits, as LAS stores
intensity.
"""

from __future__ import annotations

import contextlib
import copy
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, MissingDependencyError, PointCloudFileError
from ._common import (
    FIELD_PREFIX,
    NORMALS,
    READ_ERRORS,
    Attributes,
    attribute_names,
    intensity_limits,
    normals_to_write,
    point_attributes,
    unique_name,
)

SOURCE = "_las"
NORMAL_DIMENSIONS = ("NormalX", "NormalY", "NormalZ")
_INT32 = 2**31 - 1
_FINEST_SCALE = 1e-9


@dataclass
class LasSource:
    """What a LAS/LAZ file needs to be written back unchanged.

    Attributes:
        header: the ``laspy.LasHeader`` as read (point format, version, scales, offsets, VLRs,
            EVLRs, header fields).
        record: the raw ``laspy`` point record as read (every dimension, unscaled).
    """

    header: Any
    record: Any

    def __len__(self) -> int:
        return len(self.record)


#: Bytes of the fixed part of a variable-length record and of an extended one (LAS 1.0-1.4).
_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60


def is_backend_panic(exc: BaseException) -> bool:
    """Whether `exc` is a Rust panic of the LAZ backend (lazrs, through pyo3), which some
    damaged LAZ files cause: pyo3's PanicException derives from BaseException, and its module
    cannot be imported, so it is known by name."""
    kind = type(exc)
    return kind.__name__ == "PanicException" and kind.__module__ == "pyo3_runtime"


@contextlib.contextmanager
def panics_as_errors(path: Path) -> Iterator[None]:
    """Within it, a panic of the LAZ backend becomes the PointCloudFileError of an unreadable
    `path` (which, unlike the panic, also crosses process boundaries)."""
    try:
        yield
    except BaseException as exc:
        if is_backend_panic(exc):
            raise unreadable(path, exc) from None
        raise


def read_errors(laspy: Any) -> tuple[type[BaseException], ...]:
    """What laspy and its LAZ backend raise on a damaged file."""
    return (laspy.errors.LaspyException, *READ_ERRORS)


def check_record_counts(path: Path) -> None:
    """Refuses a header whose VLR or EVLR count cannot fit in the file, before laspy opens it
    (laspy loops over a declared count of 100 million for minutes)."""
    size = path.stat().st_size
    with open(path, "rb") as handle:
        head = handle.read(247)
    if len(head) < 104 or head[:4] != b"LASF":
        return  # not a LAS header: laspy names the problem
    header_size, _, vlrs = struct.unpack_from("<HII", head, 94)
    if header_size + vlrs * _VLR_HEADER_BYTES > size:
        raise PointCloudFileError(
            f"{path}: truncated or corrupt: its header declares {vlrs} variable-length "
            f"records, more than the file's {size} bytes can hold"
        )
    if head[25] >= 4 and len(head) >= 247:
        start, evlrs = struct.unpack_from("<QI", head, 235)
        if evlrs and start + evlrs * _EVLR_HEADER_BYTES > size:
            raise PointCloudFileError(
                f"{path}: truncated or corrupt: its header declares {evlrs} extended "
                f"variable-length records from byte {start}, beyond the file's {size} bytes"
            )


def check_point_data(path: Path, header: Any) -> None:
    """Refuses a header whose scales or offsets are not finite, a scale of 0 (every point
    would share that coordinate) or scales whose integer range overflows; and an uncompressed
    file shorter than the points its header declares, counting only the bytes before its
    extended records (LAS 1.4 EVLRs) and internal waveform data (LAS 1.3+), which would
    otherwise be read as points."""
    for axis, scale, offset in zip("XYZ", header.scales, header.offsets, strict=True):
        scale, offset = float(scale), float(offset)
        if not (math.isfinite(scale) and math.isfinite(offset) and scale != 0):
            raise PointCloudFileError(
                f"{path}: damaged header: its {axis} scale {scale:g} and offset {offset:g} "
                "must be finite, the scale non-zero")
        if not math.isfinite(abs(scale) * 2.0**31 + abs(offset)):
            raise PointCloudFileError(
                f"{path}: damaged header: its {axis} scale {scale:g} makes coordinates "
                "overflow")
    if header.are_points_compressed:
        return
    declared = int(header.point_count)
    need = header.offset_to_point_data + declared * header.point_format.size
    size = path.stat().st_size
    if need > size:
        raise PointCloudFileError(
            f"{path}: truncated or lying header: it declares {declared} points "
            f"({need} bytes with the header) but the file has {size} bytes"
        )
    after = []  # (byte, what) of the records that follow the points
    if getattr(header, "number_of_evlrs", 0):
        after.append((int(header.start_of_first_evlr), "extended records"))
    if header.global_encoding.waveform_data_packets_internal:
        after.append((int(header.start_of_waveform_data_packet_record), "waveform data"))
    for start, what in after:
        if header.offset_to_point_data <= start < need:
            raise PointCloudFileError(
                f"{path}: lying header: it declares {declared} points ({need} bytes with the "
                f"header) but its {what} begin at byte {start}")


#: GeoTIFF keys that only name or describe a system (GTCitation, GeogCitation, PCSCitation):
#: two files can word them differently for one system.
_CITATION_KEYS = frozenset({1026, 2049, 3073})
#: GeoTIFF keys that give a system by its EPSG code: projected, else geographic; vertical.
_PROJECTED_KEY, _GEOGRAPHIC_KEY, _VERTICAL_KEY = 3072, 2048, 4096
#: Key values that mean "no code": undefined (0) and user-defined (32767).
_NO_CODE = (0, 32767)


def _wkt_authority(wkt: str) -> str | None:
    """The authority code of a WKT's outermost system (``AUTHORITY["EPSG","32610"]`` of WKT1,
    ``ID["EPSG",32610]`` of WKT2, directly inside its outer brackets) as ``EPSG:32610``;
    None where it states none."""
    depth, quoted, word, start = 0, False, "", None
    for i, char in enumerate(wkt):
        if char == '"':
            quoted = not quoted
        elif quoted:
            continue
        elif char in "[(":
            depth += 1
            if depth == 2 and word.strip().upper() in ("AUTHORITY", "ID"):
                start = i + 1
            word = ""
        elif char in "])":
            if depth == 2 and start is not None:
                parts = [part.strip().strip('"') for part in wkt[start:i].split(",")]
                if len(parts) >= 2 and parts[0] and parts[1]:
                    return f"{parts[0].upper()}:{parts[1]}"
                start = None
            depth -= 1
            word = ""
        elif char == ",":
            word = ""
        else:
            word += char
    return None


@dataclass(frozen=True)
class CoordinateSystem:
    """What a LAS header states about its coordinate system, for comparing files: its WKT
    (normalised) or GeoTIFF keys (without the citation keys) where present, None where absent;
    the system's authority code where the record gives one (EPSG:..., compared instead of the
    text: one system can be written in many ways); and a short name."""

    wkt: str | None
    wkt_code: str | None
    geotiff: tuple | None
    geotiff_code: str | None
    name: str

    @classmethod
    def of(cls, header: Any) -> CoordinateSystem:
        records = [*header.vlrs, *(header.evlrs or [])]
        wkt = next((" ".join(str(r.string).replace("\0", " ").split()) for r in records
                    if type(r).__name__ == "WktCoordinateSystemVlr"), None) or None
        keys = next((r for r in records if type(r).__name__ == "GeoKeyDirectoryVlr"), None)
        geotiff, code, wkt_code = None, None, None
        name = "none stated"
        if keys is not None:
            doubles = tuple(  # laspy holds the doubles as ctypes, which compare by identity
                tuple(getattr(v, "value", v) for v in (getattr(r, "doubles", None) or ()))
                for r in records if type(r).__name__ == "GeoDoubleParamsVlr")
            geotiff = (tuple((k.id, k.tiff_tag_location, k.count, k.value_offset)
                             for k in keys.geo_keys if k.id not in _CITATION_KEYS), doubles)
            codes = {key[0]: key[3] for key in geotiff[0] if key[1] == 0}
            main = codes.get(_PROJECTED_KEY, codes.get(_GEOGRAPHIC_KEY))
            if main not in (None, *_NO_CODE):
                code = f"EPSG:{main}"
                vertical = codes.get(_VERTICAL_KEY)
                if vertical not in (None, *_NO_CODE):
                    code += f"+{vertical}"
            name = code or "GeoTIFF keys"
        if wkt:
            wkt_code = _wkt_authority(wkt)
            quoted = wkt.split('"')
            name = f'"{quoted[1]}"' if len(quoted) > 2 else "a WKT"
            if wkt_code:
                name += f" ({wkt_code})"
        return cls(wkt, wkt_code, geotiff, code, name)

    def differs_from(self, other: CoordinateSystem) -> bool:
        """True when both state the same kind of record (WKT, or GeoTIFF keys) and those
        differ: their authority codes where both give one, else the records themselves.
        Files that state none, or different kinds, cannot be compared."""
        if self.wkt and other.wkt:
            if self.wkt_code and other.wkt_code:
                return self.wkt_code != other.wkt_code
            return self.wkt != other.wkt
        if self.geotiff and other.geotiff:
            if self.geotiff_code and other.geotiff_code:  # a vertical code counts where
                # both give one (a file may leave its heights' datum unstated)
                mine, theirs = self.geotiff_code.split("+"), other.geotiff_code.split("+")
                return mine[0] != theirs[0] or (len(mine) == len(theirs) == 2
                                                and mine[1] != theirs[1])
            return self.geotiff != other.geotiff
        return False


def edit_extra_dims(header: Any, add: list[Any] | tuple = (), remove: list[str] | tuple = ()
                    ) -> None:
    """Removes the extra dimensions named in `remove` from `header` and adds `add`
    (ExtraBytesParams), keeping the other dimensions' Extra Bytes descriptors as the file had
    them: laspy rebuilds that VLR from its own dimension info, which drops their no_data,
    min, max and option bits."""
    kept = {}
    for vlr in header.vlrs.get("ExtraBytesVlr"):
        for item in vlr.extra_bytes_structs:
            kept[item.name] = type(item).from_buffer_copy(bytes(item))
    if remove:
        header.remove_extra_dims(list(remove))
    if add:
        header.add_extra_dims(list(add))
    for vlr in header.vlrs.get("ExtraBytesVlr"):
        structs = vlr.extra_bytes_structs
        for i, item in enumerate(structs):
            old = kept.get(item.name)
            if old is not None and old.data_type == item.data_type:
                structs[i] = old


#: The wave packet fields of point formats 9 and 10.
_WAVE_FIELDS = ("wavepacket_index", "wavepacket_offset", "wavepacket_size",
                "return_point_wave_location", "x_t", "y_t", "z_t")


def check_laz_waveforms(point_format_id: int, points: Any, path: Path | None = None) -> None:
    """Refuses LAZ output of point formats 9 and 10 whose `points` (a laspy record or chunk)
    have a scanner channel other than 0 and wave packet data: the lazrs encoder (0.8) then
    garbles the wave packet fields without an error (all-zero fields survive).
    PointCloudFileError naming `path`, or InputError without one (a writer given a temporary
    path)."""
    if point_format_id not in (9, 10) or not np.any(np.asarray(points["scanner_channel"])):
        return
    if not any(np.any(np.asarray(points[name])) for name in _WAVE_FIELDS):
        return
    message = (f"LAZ output of point format {point_format_id} with scanner channels other "
               "than 0 would lose its wave packet fields (a defect of the lazrs encoder); "
               "write LAS (.las) instead (for tiles, give .las inputs)")
    if path is None:
        raise InputError(message)
    raise PointCloudFileError(f"{path}: {message}")


def unfit_normal_dimensions(header: Any) -> list[str]:
    """The NormalX/Y/Z dimensions of `header` that cannot hold unit normals (integer types):
    writers replace them by float32 ones."""
    import laspy

    fmt = header.point_format
    return [name for name in NORMAL_DIMENSIONS if name in fmt.dimension_names
            and fmt.dimension_by_name(name).kind != laspy.DimensionKind.FloatingPoint]


def check_laz_backend(path: Path) -> None:
    """Refuses, before any work, a .laz `path` to write when laspy has no LAZ backend
    (lazrs or laszip); hsurf depends on lazrs, so only a broken install lacks one."""
    if path.suffix.lower() != ".laz":
        return
    import laspy

    if not laspy.LazBackend.detect_available():
        raise MissingDependencyError(
            f"{path}: writing LAZ needs a LAZ backend for laspy, and none is installed: "
            "pip install lazrs (or write .las)"
        )


def unreadable(path: Path, exc: BaseException) -> PointCloudFileError:
    """The error for a file that laspy cannot read (one wording for every LAS/LAZ path)."""
    if is_backend_panic(exc):
        return PointCloudFileError(f"{path}: not a readable LAS/LAZ file: the LAZ decoder "
                                   f"failed on damaged data ({exc})")
    return PointCloudFileError(f"{path}: not a readable LAS/LAZ file: {exc}")


def read_las(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64, every dimension as an attribute, and the ``"_las"`` source."""
    import laspy

    declared = "?"
    check_record_counts(path)
    try:
        with panics_as_errors(path), laspy.open(str(path)) as reader:
            header = reader.header
            declared = str(int(header.point_count))
            check_point_data(path, header)
            las = reader.read()
    except read_errors(laspy) as exc:
        if isinstance(exc, PointCloudFileError):
            raise
        raise unreadable(path, exc) from exc
    except MemoryError as exc:
        raise PointCloudFileError(
            f"{path}: not enough memory for the {declared} points its header declares"
        ) from exc
    if len(las.points) != int(declared):
        raise PointCloudFileError(
            f"{path}: truncated or lying header: it declares {declared} points but the file "
            f"holds {len(las.points)}"
        )
    points = np.column_stack([np.asarray(las.x, dtype=np.float64),
                              np.asarray(las.y, dtype=np.float64),
                              np.asarray(las.z, dtype=np.float64)])
    names = list(las.point_format.dimension_names)
    attributes: Attributes = {}
    if all(n in names for n in NORMAL_DIMENSIONS):
        attributes[NORMALS] = np.column_stack(
            [np.asarray(las[n], dtype=np.float32) for n in NORMAL_DIMENSIONS])
    renamed = attribute_names(names)
    for name in names:
        if name in ("X", "Y", "Z") or (NORMALS in attributes and name in NORMAL_DIMENSIONS):
            continue
        attributes[renamed[name]] = np.array(las[name])
    attributes[SOURCE] = LasSource(header=las.header, record=las.points)
    return points, attributes


def _dimension_range(info) -> tuple[float, float] | None:
    """(min, max) a standard integer dimension holds, None for floating point."""
    import laspy

    kind = info.kind
    if kind == laspy.DimensionKind.FloatingPoint:
        return None
    bits = info.num_bits
    if kind == laspy.DimensionKind.SignedInteger:
        return -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    return 0, 2**bits - 1


def _fits(array: np.ndarray, info) -> bool:
    """True when `array` can be stored in the standard dimension `info` without change."""
    if info.num_elements != 1 or array.ndim != 1:
        return False
    limits = _dimension_range(info)
    if limits is None:
        return True
    if array.dtype.kind == "f":
        if not np.all(np.isfinite(array)) or not np.all(array == np.round(array)):
            return False
    return array.size == 0 or (array.min() >= limits[0] and array.max() <= limits[1])


def _extra_params(name: str, array: np.ndarray,
                  taken: set[str]) -> list[tuple[str, np.ndarray, Any]]:
    """(dimension name, values, ExtraBytesParams) for an attribute stored as extra bytes,
    under names of at most 32 ASCII characters that are not in `taken` (then added)."""
    import laspy

    if array.dtype.kind == "b":
        array = array.astype(np.uint8)
    elif array.dtype.kind == "f" and array.dtype.itemsize not in (4, 8):
        array = array.astype(np.float32 if array.dtype.itemsize < 4 else np.float64)
    base = array.dtype.newbyteorder("<").str.lstrip("<|")
    if array.ndim == 1 or array.shape[1] in (2, 3):
        name = unique_name(name, taken, 32)
        kind = base if array.ndim == 1 else f"{array.shape[1]}{base}"
        return [(name, array, laspy.ExtraBytesParams(name, kind))]
    names = [unique_name(f"{name[:28]}_{j}", taken, 32) for j in range(array.shape[1])]
    return [(part, array[:, j], laspy.ExtraBytesParams(part, base))
            for j, part in enumerate(names)]


def _normalised_intensity(attributes: Attributes, n: int) -> Attributes:
    """With stated intensity limits (E57's intensityLimits), `intensity` normalised as LAS
    stores it: 16 bits over the sensor's range, none -> 0 and full -> 65535 (values beyond
    the limits saturate). Without them, or when the values are not (n,) finite numbers, the
    attributes are returned as they are (and intensity is kept if it fits, else as
    ``intensity_extra``)."""
    limits = intensity_limits(attributes)
    values = attributes.get("intensity")
    if limits is None or values is None:
        return attributes
    values = np.asarray(values)
    if values.shape != (n,) or values.dtype.kind not in "iuf" or not np.isfinite(values).all():
        return attributes
    low, high = limits
    if (low, high) == (0.0, 65535.0) and values.dtype.kind in "iu":
        return attributes
    scaled = (values.astype(np.float64) - low) * (65535 / (high - low))
    return {**attributes, "intensity": np.clip(np.round(scaled), 0, 65535).astype(np.uint16)}


def _raw_values(name: str, values: np.ndarray, info: Any) -> np.ndarray:
    """The stored integers of a scaled extra dimension of several elements, each element by
    its own scale and offset (laspy's setter checks every element against the first's
    range, so an unchanged array whose elements have different scales did not fit)."""
    raw = np.round((np.asarray(values, dtype=np.float64) - info.offsets) / info.scales)
    dtype = np.dtype(info.dtype.base)
    limits = np.iinfo(dtype)
    if raw.size and not (np.isfinite(raw).all() and raw.min() >= limits.min
                         and raw.max() <= limits.max):
        raise ValueError(f"values of {name!r} do not fit its {dtype} storage after its scales "
                         f"{list(info.scales)} and offsets {list(info.offsets)}")
    return raw.astype(dtype)


def _new_header(points: np.ndarray, attributes: Attributes):
    import laspy

    rgb = all(c in attributes for c in ("red", "green", "blue"))
    header = laspy.LasHeader(point_format=7 if rgb else 6, version="1.4")
    header.generating_software = "hsurf"
    if len(points):
        lo, hi = points.min(axis=0), points.max(axis=0)
    else:
        lo = hi = np.zeros(3)
    offsets = np.floor((lo + hi) / 2)
    deviation = np.maximum(np.abs(hi - offsets), np.abs(lo - offsets))
    scales = np.array([
        max(_FINEST_SCALE, 10.0 ** math.ceil(math.log10(max(d, 1e-300) / 2e9)))
        for d in deviation
    ])
    header.offsets = offsets
    header.scales = scales
    return header


def _quantise(points: np.ndarray, scales: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """(N, 3) int32 coordinates, or None when some do not fit 32 bits."""
    with np.errstate(invalid="ignore", over="ignore"):
        counts = np.round((points - offsets) / scales)
    if counts.size and np.abs(counts).max() > _INT32:
        return None
    return counts.astype(np.int32)


def write_las(
    path: Path,
    points: np.ndarray,
    normals: np.ndarray | None,
    attributes: Attributes,
    compress: bool | None = None,
) -> None:
    """LAS (or LAZ: `compress`, by default from the suffix .laz) as described above."""
    import laspy
    from laspy.point.record import ScaleAwarePointRecord

    n = len(points)
    if not np.isfinite(points).all():
        raise InputError("LAS cannot store NaN or infinite coordinates")
    if compress is None:
        compress = path.name.lower().endswith(".laz")
    normals = normals_to_write(normals, attributes)
    source = attributes.get(SOURCE)
    if source is None:
        attributes = _normalised_intensity(attributes, n)
    header = copy.deepcopy(source.header) if source is not None else _new_header(points,
                                                                                 attributes)
    if normals is not None:  # integer NormalX/Y/Z would truncate the normals: float32 ones
        edit_extra_dims(header, remove=unfit_normal_dimensions(header))
    fmt = header.point_format
    existing = {d.name: d for d in fmt.dimensions}
    lowered = {name.lower() for name in existing}
    assign: list[tuple[str, np.ndarray]] = []
    extras: list[tuple[str, np.ndarray, Any]] = []
    taken = set(existing)  # a new dimension never takes an existing one's name
    for name, array in point_attributes(attributes, n):
        if name in ("X", "Y", "Z", "x", "y", "z"):
            continue
        if (name not in existing and name.startswith(FIELD_PREFIX + "_")
                and name[len(FIELD_PREFIX):] in existing):
            name = name[len(FIELD_PREFIX):]  # the file's own dimension "_..." (attribute_names)
        info = existing.get(name)
        if info is not None and (not info.is_standard or _fits(array, info)):
            assign.append((name, array))
            continue
        if info is not None or name.lower() in lowered:
            name = f"{name}_extra"
        if name in existing:  # an extra dimension of the source: stored back into it
            assign.append((name, array))
            continue
        for dim, values, params in _extra_params(name, array, taken):
            if dim in existing:
                assign.append((dim, values))
            else:
                extras.append((dim, values, params))
    if normals is not None:
        extras += [(dim, normals[:, i], laspy.ExtraBytesParams(dim, "f4", "hsurf normal"))
                   for i, dim in enumerate(NORMAL_DIMENSIONS) if dim not in existing]
        assign += [(dim, normals[:, i]) for i, dim in enumerate(NORMAL_DIMENSIONS)
                   if dim in existing]
    if extras:
        edit_extra_dims(header, add=[params for _, _, params in extras])
    counts = _quantise(points, header.scales, header.offsets)
    if counts is None:
        header.offsets = np.floor((points.min(axis=0) + points.max(axis=0)) / 2)
        counts = _quantise(points, header.scales, header.offsets)
        if counts is None:
            raise InputError(
                f"coordinates span too much for the LAS scales {list(header.scales)} "
                "(32-bit integers)"
            )
    record = ScaleAwarePointRecord.zeros(n, header=header)
    if source is not None and len(source) == n:
        for field in source.record.array.dtype.names:
            record.array[field] = source.record.array[field]
    try:
        for name, values in assign + [(name, values) for name, values, _ in extras]:
            info = header.point_format.dimension_by_name(name)
            if (info.scales is not None and not info.is_standard and info.num_elements > 1
                    and np.dtype(info.dtype.base).kind in "iu"):
                record.array[name] = _raw_values(name, values, info)
            else:
                record[name] = values
    except (ValueError, OverflowError, TypeError) as exc:
        raise InputError(f"cannot store attribute {name!r} in the LAS file: {exc}") from exc
    for i, axis in enumerate("XYZ"):
        record.array[axis] = counts[:, i]
    if compress:
        check_laz_waveforms(fmt.id, record)
    las = laspy.LasData(header=header, points=record)
    try:
        with open(path, "wb") as handle:
            las.write(handle, do_compress=compress)
    except (laspy.errors.LaspyException, RuntimeError) as exc:
        raise PointCloudFileError(f"{path}: cannot write LAS/LAZ: {exc}") from exc
