"""E57 (ASTM E2807) files of terrestrial and indoor laser scans, through ``pye57``'s bindings
of libE57Format (optional: ``pip install 'hsurf[e57]'``).

Reading: every 3D scan of the file (``data3D``), in file order, in the file's coordinates:
each scan's pose (rotation quaternion and translation) is applied, to the points and (its
rotation only) to their normals, and spherical coordinates (range, azimuth, elevation) are
converted first. Points flagged invalid (``cartesianInvalidState`` or
``sphericalInvalidState`` not 0: no range, or none at all) are left out. Every other numeric
field becomes an attribute: the E57 normals extension's ``nor:normalX/Y/Z`` as
``"normals"``; ``colorRed``/``colorGreen``/``colorBlue`` as ``red``/``green``/``blue``, uint8
when full intensity is 255 and uint16 when it is 65535 (the scan's ``colorLimits``, else the
fields' declared range; another range is stretched over 16 bits, and 8-bit scans widen to 16
bits when another scan has 16), as :mod:`hsurf.io.colours` expects; the others under their
E57 names (``intensity``, ``rowIndex``, ``timeStamp``, ...; an extension's ``prefix:name`` as
``prefix_name``), in the smallest dtype that holds the field's declared range. The
intensity's limits (``intensityLimits``, else an integer field's declared range) become
``"_intensity_limits"``; scans of different limits are put on 0..1 (float32) before they
merge, unless one has none. A field missing from some of the scans is left out. With
several scans, ``"scan"`` is each point's scan (in file order). Where the scans have poses,
the scanners' positions are known: ``"_viewpoint"`` (3,) for a file of one scan, else
``"_scan_origins"`` (S, 3) float64, so that ``_scan_origins[scan]`` is each point's own
scanner.

Writing: one scan per sensor, coordinates as 64-bit floats in the scan's frame (the sensor
at its origin: the pose is a translation to ``_scan_origins[s]`` or ``"_viewpoint"``; no pose
when neither is given), normals as float32 ``nor:normalX/Y/Z``, and the standard per-point
fields among the attributes (``intensity``, colours with the limits that mean full
intensity, row / column / return indices, ``timeStamp`` and the invalid flags; the
intensity's limits are ``"_intensity_limits"``, else :func:`_usual_limits`). E57 has no
place for other attributes without an extension, so they are not written. A scan's
coordinates are stored relative to its sensor, so they read back within a rounding step of
the sensor's coordinates (exactly when no sensor is given).
"""

from __future__ import annotations

import contextlib
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, MissingDependencyError, PointCloudFileError, first_line
from ._common import (
    INTENSITY_LIMITS,
    NORMALS,
    VIEWPOINT,
    Attributes,
    intensity_limits,
    normals_to_write,
    point_attributes,
)

NORMALS_URI = "http://www.libe57.org/E57_NOR_surface_normals.txt"
SCAN = "scan"
SCAN_ORIGINS = "_scan_origins"
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_NORMAL_FIELDS = ("nor:normalX", "nor:normalY", "nor:normalZ")
_INVALID = ("cartesianInvalidState", "sphericalInvalidState")
_COLOURS = ("colorRed", "colorGreen", "colorBlue")
_RENAMED = dict(zip(_COLOURS, ("red", "green", "blue"), strict=True))
#: Standard per-point fields a writer stores when the attributes have them (E57 names).
_STANDARD = ("intensity", "colorRed", "colorGreen", "colorBlue", "rowIndex", "columnIndex",
             "returnIndex", "returnCount", "timeStamp", "isIntensityInvalid", "isColorInvalid",
             "isTimeStampInvalid")
_CHUNK = 1 << 20  # records per read or write call
#: How libE57Format's messages end when the file system failed it.
_IO_ERRORS = ("(ErrorWriteFailed)", "(ErrorReadFailed)", "(ErrorLSeekFailed)",
              "(ErrorCloseFailed)", "(ErrorOpenFailed)")
#: pye57's buffers take the integer formats b B h H l L q, where l and L mean 32 bits (as on
#: Windows) though NumPy's int64 is l on Linux: wider integers go through long long (q).
_INTEGER = np.longlong


def _libe57() -> Any:
    """pye57's libE57Format module, or MissingDependencyError."""
    try:
        from pye57 import libe57
    except ImportError as exc:  # also a missing system library of the wheel
        raise MissingDependencyError(
            f"E57 files need pye57 ({exc}): pip install 'hsurf[e57]' (or pip install pye57)"
        ) from exc
    return libe57


def check_backend(path: Path | None = None) -> None:
    """MissingDependencyError, before any work, when pye57 is not installed (`path`: the
    file to be written, for :class:`hsurf.io.formats.Format`'s check)."""
    _libe57()


def _typed(libe57: Any, node: Any) -> Any:
    kinds = {libe57.NodeType.E57_FLOAT: libe57.FloatNode,
             libe57.NodeType.E57_INTEGER: libe57.IntegerNode,
             libe57.NodeType.E57_SCALED_INTEGER: libe57.ScaledIntegerNode}
    kind = kinds.get(node.type())
    return None if kind is None else kind(node)


def _field_dtype(libe57: Any, node: Any) -> np.dtype:
    """The dtype a prototype field is read into: float32 / float64 as the file stores floats,
    float64 for scaled integers, the smallest integer type that holds an integer's range."""
    if isinstance(node, libe57.FloatNode):
        single = node.precision() == libe57.FloatPrecision.E57_SINGLE
        return np.dtype(np.float32 if single else np.float64)
    if isinstance(node, libe57.ScaledIntegerNode):
        return np.dtype(np.float64)
    low, high = int(node.minimum()), int(node.maximum())
    for kind in (np.uint8, np.uint16) if low >= 0 else (np.int8, np.int16):
        info = np.iinfo(kind)
        if info.min <= low and high <= info.max:
            return np.dtype(kind)
    return np.dtype(np.longlong)  # see _INTEGER


def _rotation(scan: Any) -> np.ndarray:
    """The (3, 3) rotation of a scan's pose (identity when it has none)."""
    if not (scan.isDefined("pose") and scan.isDefined("pose/rotation")):
        return np.eye(3)
    rotation = scan["pose"]["rotation"]
    w, x, y, z = (float(rotation[name].value()) for name in ("w", "x", "y", "z"))
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"the pose's rotation quaternion ({w}, {x}, {y}, {z}) is not a rotation")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _translation(scan: Any) -> np.ndarray:
    if not (scan.isDefined("pose") and scan.isDefined("pose/translation")):
        return np.zeros(3)
    translation = scan["pose"]["translation"]
    return np.array([float(translation[name].value()) for name in ("x", "y", "z")])


def _read_fields(libe57: Any, image: Any,
                 scan: Any) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    """Every numeric prototype field of one scan, as full-length arrays, and the declared
    (minimum, maximum) of its integer fields."""
    points = scan["points"]
    prototype = libe57.StructureNode(points.prototype())
    count = int(points.childCount())
    fields: dict[str, np.ndarray] = {}
    ranges: dict[str, tuple[int, int]] = {}
    for i in range(prototype.childCount()):
        node = _typed(libe57, prototype.get(i))
        if node is not None:
            name = prototype.get(i).elementName()
            dtype = np.float64 if name in _CARTESIAN + _SPHERICAL else _field_dtype(libe57, node)
            fields[name] = np.empty(count, dtype)
            if isinstance(node, libe57.IntegerNode):
                ranges[name] = (int(node.minimum()), int(node.maximum()))
    if not fields or count == 0:
        return fields, ranges
    chunks, buffers = _chunk_buffers(libe57, image, fields)
    reader = points.reader(buffers)
    try:
        done = 0
        while done < count:
            got = int(reader.read())
            if got == 0:
                raise ValueError(f"a scan's data ends after {done} of its {count} points")
            got = min(got, count - done)
            for name, chunk in chunks.items():
                fields[name][done:done + got] = chunk[:got]
            done += got
    finally:
        reader.close()
    return fields, ranges


def _field_limits(scan: Any, ranges: dict[str, tuple[int, int]], group: str,
                  name: str) -> tuple[float, float] | None:
    """The values of a colour or intensity field that mean none and full intensity: the
    scan's ``colorLimits`` / ``intensityLimits`` (`group`) when it states them, else the
    field's declared range (None for a floating-point field without limits)."""
    ends = (f"{name}Minimum", f"{name}Maximum")
    if all(scan.isDefined(f"{group}/{end}") for end in ends):
        low, high = (scan[group][end].value() for end in ends)
        if all(isinstance(v, int | float) for v in (low, high)):
            return float(low), float(high)
    return ranges.get(name)


def _standard_colours(libe57: Any, scan: Any, fields: dict[str, np.ndarray],
                      ranges: dict[str, tuple[int, int]]) -> None:
    """In place: integer colour fields as uint8 (full intensity 255) or uint16 (65535), from
    their range (:func:`_field_limits`); other ranges are stretched over 16 bits, values
    beyond the range saturate. Floating-point colours stay as they are."""
    for name in _COLOURS:
        values = fields.get(name)
        span = _field_limits(scan, ranges, "colorLimits", name)
        if values is None or span is None or values.dtype.kind not in "iu":
            continue
        low, high = span
        if (low, high) == (0, 255):
            fields[name] = np.clip(values, 0, 255).astype(np.uint8)
        elif (low, high) == (0, 65535):
            fields[name] = np.clip(values, 0, 65535).astype(np.uint16)
        elif high > low:
            scaled = (values.astype(np.float64) - low) * (65535 / (high - low))
            fields[name] = np.clip(np.round(scaled), 0, 65535).astype(np.uint16)


def _chunk_buffers(libe57: Any, image: Any,
                   arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], Any]:
    """Chunk arrays (up to _CHUNK records, the dtypes of `arrays`) and libE57 buffers over
    them, converting and scaling, for a reader or writer of the fields named by `arrays`.
    The buffers hold raw pointers: the caller keeps the chunks alive while they are used."""
    capacity = min(len(next(iter(arrays.values()))), _CHUNK)
    chunks = {name: np.empty(capacity, array.dtype) for name, array in arrays.items()}
    buffers = libe57.VectorSourceDestBuffer()
    for name, chunk in chunks.items():
        buffers.append(libe57.SourceDestBuffer(image, name, chunk, capacity, True, True))
    return chunks, buffers


def _scan_cloud(libe57: Any, image: Any, scan: Any
                ) -> tuple[np.ndarray, dict[str, np.ndarray], tuple[float, float] | None]:
    """One scan's valid points (N, 3) float64 in file coordinates, its other fields
    (normals turned into file coordinates too, colours as :func:`_standard_colours` says)
    and its intensity's limits (:func:`_field_limits`; None when unknown)."""
    fields, ranges = _read_fields(libe57, image, scan)
    _standard_colours(libe57, scan, fields, ranges)
    intensity = _field_limits(scan, ranges, "intensityLimits", "intensity")
    if intensity is not None and not intensity[0] < intensity[1]:
        intensity = None
    if all(name in fields for name in _CARTESIAN):
        local = np.column_stack([fields[name] for name in _CARTESIAN])
    elif all(name in fields for name in _SPHERICAL):
        r, azimuth, elevation = (fields[name] for name in _SPHERICAL)
        flat = r * np.cos(elevation)
        local = np.column_stack([flat * np.cos(azimuth), flat * np.sin(azimuth),
                                 r * np.sin(elevation)])
    else:
        raise ValueError(f"a scan has neither cartesian nor spherical coordinates (fields: "
                         f"{', '.join(fields) or 'none'})")
    valid = np.ones(len(local), dtype=bool)
    for name in _INVALID:
        if name in fields:
            valid &= fields[name] == 0
    for name in _CARTESIAN + _SPHERICAL + _INVALID:
        fields.pop(name, None)
    turn = _rotation(scan)
    points = local[valid] @ turn.T + _translation(scan)
    kept = {name: array[valid] for name, array in fields.items()}
    if all(name in kept for name in _NORMAL_FIELDS):  # directions: rotated, not moved
        normals = np.column_stack([kept[name] for name in _NORMAL_FIELDS]) @ turn.T
        for axis, name in enumerate(_NORMAL_FIELDS):
            kept[name] = normals[:, axis].astype(kept[name].dtype)
    return points, kept, intensity


def _attribute_name(field: str) -> str:
    return _RENAMED.get(field, field.replace(":", "_"))


def read_e57(path: Path) -> tuple[np.ndarray, Attributes]:
    """Points (N, 3) float64 and attributes of every scan, as the module docstring says."""
    libe57 = _libe57()
    try:
        image = libe57.ImageFile(str(path), "r")
    except libe57.E57Exception as exc:
        raise PointCloudFileError(f"{path}: not a readable E57 file: {first_line(exc)}") from None
    try:
        root = image.root()
        if not root.isDefined("data3D") or root["data3D"].childCount() == 0:
            raise PointCloudFileError(f"{path}: the E57 file holds no 3D scans (data3D)")
        data3d = root["data3D"]
        scans = [_scan_cloud(libe57, image, data3d[i]) for i in range(data3d.childCount())]
        posed = all(data3d[i].isDefined("pose") for i in range(data3d.childCount()))
        origins = np.array([_translation(data3d[i]) for i in range(data3d.childCount())])
    except libe57.E57Exception as exc:
        raise PointCloudFileError(f"{path}: cannot read as E57: {first_line(exc)}") from None
    finally:
        image.close()
    points = np.concatenate([cloud for cloud, _, _ in scans])
    common = [name for name in scans[0][1] if all(name in fields for _, fields, _ in scans)]
    for name in set(common) & set(_COLOURS):  # one depth for all scans: 8 bits widen to 16
        if any(fields[name].dtype == np.uint16 for _, fields, _ in scans):
            for _, fields, _ in scans:
                if fields[name].dtype == np.uint8:
                    fields[name] = fields[name].astype(np.uint16) * np.uint16(257)
    attributes: Attributes = {}
    if "intensity" in common:
        limits = _common_intensity(scans)
        if limits is not None:
            attributes[INTENSITY_LIMITS] = np.array(limits, dtype=np.float64)
    for name in common:
        attributes[_attribute_name(name)] = np.concatenate([fields[name]
                                                            for _, fields, _ in scans])
    if all(_attribute_name(name) in attributes for name in _NORMAL_FIELDS):
        attributes[NORMALS] = np.column_stack(
            [attributes.pop(_attribute_name(name)) for name in _NORMAL_FIELDS]
        ).astype(np.float32)
    if len(scans) == 1:
        if posed:
            attributes[VIEWPOINT] = origins[0]
    else:
        kind = np.uint16 if len(scans) <= np.iinfo(np.uint16).max else np.uint32
        attributes[SCAN] = np.repeat(np.arange(len(scans), dtype=kind),
                                     [len(cloud) for cloud, _, _ in scans])
        if posed:
            attributes[SCAN_ORIGINS] = origins
    return points, attributes


def _common_intensity(scans: list[tuple[np.ndarray, dict[str, np.ndarray],
                                         tuple[float, float] | None]]
                      ) -> tuple[float, float] | None:
    """The intensity limits of the merged scans. Scans of different limits are brought onto
    0..1 first (float32, in place), so that one value means one return strength in every
    scan; with a scan whose limits are unknown they are merged as stored (None)."""
    spans = [span for _, _, span in scans]
    if all(span == spans[0] for span in spans):
        return spans[0]
    if any(span is None for span in spans):
        return None
    for _, fields, (low, high) in scans:
        values = fields["intensity"].astype(np.float64)
        fields["intensity"] = ((values - low) / (high - low)).astype(np.float32)
    return 0.0, 1.0


def _groups(n: int, attributes: Attributes) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """(row indices, sensor position or None when unknown) of each scan to write."""
    origins = attributes.get(SCAN_ORIGINS)
    scan = attributes.get(SCAN)
    if origins is None:
        viewpoint = attributes.get(VIEWPOINT)
        origin = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
        if origin is not None and (origin.shape != (3,) or not np.isfinite(origin).all()):
            raise InputError(f"attributes[{VIEWPOINT!r}] must be 3 finite numbers, got "
                             f"{viewpoint!r}")
        return [(np.arange(n), origin)]
    origins = np.asarray(origins, dtype=np.float64)
    if origins.ndim != 2 or origins.shape[1] != 3 or not np.isfinite(origins).all():
        raise InputError(f"attributes[{SCAN_ORIGINS!r}] must be (S, 3) finite positions, got "
                         f"shape {origins.shape}" + ("" if origins.ndim != 2 or
                                                     origins.shape[1] != 3 else
                                                     " with NaN or infinite values"))
    if scan is None:
        raise InputError(f"attributes[{SCAN_ORIGINS!r}] needs attributes[{SCAN!r}], the scan "
                         "of each point")
    scan = np.asarray(scan)
    if scan.shape != (n,) or scan.dtype.kind not in "iu":
        raise InputError(f"attributes[{SCAN!r}] must be ({n},) integers, got shape "
                         f"{scan.shape} dtype {scan.dtype}")
    if n and (scan.min() < 0 or scan.max() >= len(origins)):
        raise InputError(f"attributes[{SCAN!r}] must index the {len(origins)} scan origins "
                         f"(0..{len(origins) - 1}), got values {scan.min()}..{scan.max()}")
    order = np.argsort(scan, kind="stable")
    bounds = np.searchsorted(scan[order], np.arange(len(origins) + 1))
    return [(order[bounds[s]:bounds[s + 1]], origins[s]) for s in range(len(origins))
            if bounds[s + 1] > bounds[s] or n == 0]


def _float_node(libe57: Any, image: Any, values: np.ndarray, single: bool) -> Any:
    finite = values[np.isfinite(values)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    precision = libe57.FloatPrecision.E57_SINGLE if single else libe57.FloatPrecision.E57_DOUBLE
    if single:
        low, high = float(np.float32(low)), float(np.float32(high))
    return libe57.FloatNode(image, low, precision, low, high)


def _prototype_field(libe57: Any, image: Any, name: str,
                     values: np.ndarray) -> tuple[Any, np.ndarray]:
    """The prototype node of a per-point field and the array to write it from. Its declared
    range is the data's, except for unsigned integer colours: their type's (0..255 or
    0..65535), which readers take as full intensity."""
    if values.dtype.kind in "biu":
        low, high = (int(values.min()), int(values.max())) if values.size else (0, 0)
        if high > np.iinfo(np.int64).max:
            raise InputError(f"attribute {name!r}: values up to {high} do not fit E57's 64-bit "
                             "signed integers")
        if name in _COLOURS and low >= 0:  # declared: the range meaning full intensity
            low, high = 0, _full_scale(values.dtype, high)
        return libe57.IntegerNode(image, low, low, high), values.astype(_INTEGER)
    single = values.dtype.itemsize <= 4
    values = values.astype(np.float32 if single else np.float64)
    node = _float_node(libe57, image, values, single)
    if name in _COLOURS and node.minimum() >= 0 and node.maximum() <= 255:
        precision = node.precision()
        node = libe57.FloatNode(image, 0.0, precision, 0.0, 1.0 if node.maximum() <= 1 else 255.0)
    return node, values


def _full_scale(dtype: np.dtype, largest: int) -> int:
    """Full intensity of integer colours: 255 for uint8, 65535 for uint16, else the
    smallest of 255, 65535 and `largest` that holds `largest`."""
    if dtype == np.uint8:
        return 255
    if dtype == np.uint16:
        return 65535
    return 255 if largest <= 255 else 65535 if largest <= 65535 else largest


def _root(libe57: Any, image: Any) -> None:
    """The elements ASTM E2807 requires of the root, and the normals extension."""
    image.extensionsAdd("", libe57.E57_V1_0_URI)
    image.extensionsAdd("nor", NORMALS_URI)
    root = image.root()
    for name, text in (("formatName", "ASTM E57 3D Imaging Data File"),
                       ("guid", f"{{{uuid.uuid4()}}}"),
                       ("e57LibraryVersion", libe57.E57_LIBRARY_ID)):
        root.set(name, libe57.StringNode(image, text))
    root.set("versionMajor", libe57.IntegerNode(image, libe57.E57_FORMAT_MAJOR))
    root.set("versionMinor", libe57.IntegerNode(image, libe57.E57_FORMAT_MINOR))
    root.set("data3D", libe57.VectorNode(image, True))
    root.set("images2D", libe57.VectorNode(image, True))


def _limits(libe57: Any, image: Any, names: tuple[str, ...], nodes: list[Any]) -> Any:
    """A ``*Limits`` structure from the prototype nodes' declared ranges."""
    limits = libe57.StructureNode(image)
    for name, node in zip(names, nodes, strict=True):
        kind = libe57.IntegerNode if isinstance(node, libe57.IntegerNode) else libe57.FloatNode
        limits.set(f"{name}Minimum", kind(image, node.minimum()))
        limits.set(f"{name}Maximum", kind(image, node.maximum()))
    return limits


def _usual_limits(values: np.ndarray, dtype: np.dtype) -> tuple[float, float] | None:
    """Intensity limits when none are stated: the full range of 8- and 16-bit unsigned
    integers (LAS intensity is 16 bits over the sensor's range), 0..1 for floats within it;
    else None (the data's range is declared)."""
    if dtype in (np.uint8, np.uint16):
        return 0.0, float(np.iinfo(dtype).max)
    if dtype.kind == "f" and values.size and values.min() >= 0 and values.max() <= 1:
        return 0.0, 1.0
    return None


def _stated_limits(libe57: Any, image: Any, name: str, limits: tuple[float, float]) -> Any:
    """A ``*Limits`` structure of the given (none, full) values: integers when both are."""
    structure = libe57.StructureNode(image)
    whole = all(float(v).is_integer() and abs(v) < 2**63 for v in limits)
    for end, value in zip(("Minimum", "Maximum"), limits, strict=True):
        node = libe57.IntegerNode(image, int(value)) if whole else libe57.FloatNode(image, value)
        structure.set(f"{name}{end}", node)
    return structure


def _write_scan(libe57: Any, image: Any, index: int, local: np.ndarray,
                origin: np.ndarray | None, columns: dict[str, np.ndarray],
                limits: tuple[float, float] | None = None) -> None:
    scan = libe57.StructureNode(image)
    image.root()["data3D"].append(scan)
    scan.set("guid", libe57.StringNode(image, f"{{{uuid.uuid4()}}}"))
    scan.set("name", libe57.StringNode(image, f"scan {index}"))
    scan.set("description", libe57.StringNode(image, "written by hsurf"))
    prototype = libe57.StructureNode(image)
    arrays: dict[str, np.ndarray] = {}
    nodes: dict[str, Any] = {}
    for axis, name in enumerate(_CARTESIAN):
        arrays[name] = np.ascontiguousarray(local[:, axis])
        nodes[name] = _float_node(libe57, image, arrays[name], single=False)
    for name, values in columns.items():
        nodes[name], arrays[name] = _prototype_field(libe57, image, name, values)
    for name, node in nodes.items():
        prototype.set(name, node)
    bounds = libe57.StructureNode(image)
    for axis, name in zip("xyz", _CARTESIAN, strict=True):
        bounds.set(f"{axis}Minimum", libe57.FloatNode(image, nodes[name].minimum()))
        bounds.set(f"{axis}Maximum", libe57.FloatNode(image, nodes[name].maximum()))
    scan.set("cartesianBounds", bounds)
    if "intensity" in nodes:
        limits = limits or _usual_limits(arrays["intensity"], columns["intensity"].dtype)
        scan.set("intensityLimits", _limits(libe57, image, ("intensity",), [nodes["intensity"]])
                 if limits is None else _stated_limits(libe57, image, "intensity", limits))
    if all(name in nodes for name in _COLOURS):
        scan.set("colorLimits", _limits(libe57, image, _COLOURS, [nodes[c] for c in _COLOURS]))
    if origin is not None:  # no pose where the sensor is not known
        pose = libe57.StructureNode(image)
        rotation = libe57.StructureNode(image)
        for name, value in zip("wxyz", (1.0, 0.0, 0.0, 0.0), strict=True):
            rotation.set(name, libe57.FloatNode(image, value))
        translation = libe57.StructureNode(image)
        for name, value in zip("xyz", origin, strict=True):
            translation.set(name, libe57.FloatNode(image, float(value)))
        pose.set("rotation", rotation)
        pose.set("translation", translation)
        scan.set("pose", pose)
    points = libe57.CompressedVectorNode(image, prototype, libe57.VectorNode(image, True))
    scan.set("points", points)
    count = len(local)
    if count == 0:
        return
    chunks, buffers = _chunk_buffers(libe57, image, arrays)
    capacity = len(next(iter(chunks.values())))
    writer = points.writer(buffers)
    try:
        for start in range(0, count, capacity):
            stop = min(start + capacity, count)
            for name, chunk in chunks.items():
                chunk[:stop - start] = arrays[name][start:stop]
            writer.write(stop - start)
    finally:
        writer.close()


def _columns(n: int, normals: np.ndarray | None, attributes: Attributes) -> dict[str, np.ndarray]:
    """The per-point fields to write, under their E57 names."""
    names = {_attribute_name(field): field for field in _STANDARD}
    columns: dict[str, np.ndarray] = {}
    for name, array in point_attributes(attributes, n):
        if name in names and array.ndim == 1:
            columns[names[name]] = array
    if normals is not None:
        for axis, name in enumerate(_NORMAL_FIELDS):
            columns[name] = np.ascontiguousarray(normals[:, axis])
    return columns


def write_e57(path: Path, points: np.ndarray, normals: np.ndarray | None,
              attributes: Attributes) -> None:
    """E57 as the module docstring says: one scan per sensor position, 64-bit coordinates."""
    libe57 = _libe57()
    n = len(points)
    if not np.isfinite(points).all():
        raise InputError("E57 cannot store NaN or infinite coordinates")
    normals = normals_to_write(normals, attributes)
    columns = _columns(n, normals, attributes)
    groups = _groups(n, attributes)
    limits = intensity_limits(attributes)
    try:
        image = libe57.ImageFile(str(path), "w")
    except libe57.E57Exception as exc:
        raise OSError(first_line(exc)) from None
    closing = False
    try:
        _root(libe57, image)
        for index, (rows, origin) in enumerate(groups):
            local = np.asarray(points[rows], dtype=np.float64)
            if origin is not None:
                local = local - origin
            _write_scan(libe57, image, index, local, origin,
                        {name: values[rows] for name, values in columns.items()}, limits)
        closing = True
        image.close()  # writes the XML section: a full disk shows here
    except BaseException as exc:
        with contextlib.suppress(Exception):
            image.cancel()  # closes and deletes the unfinished file
        if isinstance(exc, libe57.E57Exception | IndexError):
            # libE57 reports a full disk as its own error, from a write or from close()
            failed = closing or first_line(exc).endswith(_IO_ERRORS)
            raise (OSError if failed else ValueError)(first_line(exc)) from None
        raise
