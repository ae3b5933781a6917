"""Colours between formats: each writer gets them in its format's convention, losslessly.

Readers keep colours as the file stores them:

- LAS: ``red``, ``green``, ``blue`` uint16 over the full 16-bit range (the LAS specification);
- PLY: ``red``, ``green``, ``blue`` and optional ``alpha``, usually uint8;
- PCD: one packed field, ``rgb`` (0x00RRGGBB) or ``rgba`` (0xAARRGGBB), as the bits of a
  float32 (PCL's usual ``F 4``) or a uint32.

:func:`for_format` converts them for the format about to be written, and only where nothing
is lost:

- to LAS: 8-bit channels become 16-bit (x 257: 0 -> 0, 255 -> 65535); a packed colour is
  unpacked first (its alpha, which LAS has no dimension for, is kept as ``alpha``);
- to PLY and E57: a packed colour becomes uint8 ``red``, ``green``, ``blue`` (and ``alpha``);
- to PCD: 8-bit channels are packed into float32 ``rgb`` (``rgba`` with alpha), as PCL writes;
- to PLY, E57 and PCD, 16-bit channels that are all multiples of 257 (an 8-bit colour stored in
  LAS) count as 8-bit. Other 16-bit colours stay 16-bit: uint16 PLY properties, E57 colour
  limits of 0..65535, and separate PCD fields rather than a packed colour (8 bits a channel).

Floating-point channels are left alone (whether 1.0 or 255 means full intensity is not
knowable), as are a packed colour beside separate channels, channels that are not one value
per point, and a LAS output written from a LAS source (its dimensions are copied as they
are).
"""

from __future__ import annotations

import numpy as np

from ._common import Attributes
from .las import SOURCE as LAS_SOURCE

CHANNELS = ("red", "green", "blue")
ALPHA = "alpha"
PACKED = ("rgb", "rgba")
_TO_16_BIT = 257  # 255 * 257 == 65535: the 8-bit range stretched over the 16-bit one


def _channels(attributes: Attributes) -> list[str] | None:
    """Names of the separate colour channels present (red, green, blue [, alpha]), or None."""
    if not all(name in attributes for name in CHANNELS):
        return None
    return [*CHANNELS, ALPHA] if ALPHA in attributes else list(CHANNELS)


def _is_unsigned(values: np.ndarray, size: int) -> bool:
    """True for unsigned integers of `size` bytes, in either byte order."""
    return values.dtype.kind == "u" and values.dtype.itemsize == size


def _eight_bit(values: np.ndarray) -> np.ndarray | None:
    """`values` as uint8 when they are 8-bit: uint8, or uint16 multiples of 257; else None."""
    if _is_unsigned(values, 1):
        return values
    if _is_unsigned(values, 2) and not np.any(values % _TO_16_BIT):
        return (values // _TO_16_BIT).astype(np.uint8)
    return None


def _unpack(attributes: Attributes) -> dict[str, np.ndarray] | None:
    """uint8 channels of the packed colour (``rgb`` or ``rgba``), or None when there is none."""
    names = [name for name in PACKED if name in attributes]
    if len(names) != 1:
        return None
    packed = np.asarray(attributes[names[0]])
    if packed.dtype.itemsize != 4 or packed.dtype.kind not in "fiu":
        return None
    bits = packed.astype(packed.dtype.newbyteorder("=")).view(np.uint32)
    channels = {name: ((bits >> shift) & 0xFF).astype(np.uint8)
                for name, shift in zip(CHANNELS, (16, 8, 0), strict=True)}
    if names[0] == "rgba":
        channels[ALPHA] = (bits >> 24).astype(np.uint8)
    return channels


def _replace(attributes: Attributes, old: list[str], new: dict[str, np.ndarray]) -> Attributes:
    """A copy of `attributes` with the `old` names replaced by `new`, where the first stood."""
    out: Attributes = {}
    for name, value in attributes.items():
        if name == old[0]:
            out.update(new)
        elif name not in old:
            out[name] = value
    return out


def _to_las(attributes: Attributes) -> Attributes:
    if LAS_SOURCE in attributes:
        return attributes
    names = _channels(attributes)
    if names is None:
        unpacked = _unpack(attributes)
        if unpacked is None:
            return attributes
        packed = [name for name in PACKED if name in attributes]
        attributes = _replace(attributes, packed, unpacked)
    channels = [np.asarray(attributes[name]) for name in CHANNELS]
    if not all(_is_unsigned(values, 1) for values in channels):
        return attributes
    stretched = {name: values.astype(np.uint16) * np.uint16(_TO_16_BIT)
                 for name, values in zip(CHANNELS, channels, strict=True)}
    return {**attributes, **stretched}


def _to_ply(attributes: Attributes) -> Attributes:
    names = _channels(attributes)
    if names is None:
        unpacked = _unpack(attributes)
        if unpacked is None:
            return attributes
        return _replace(attributes, [name for name in PACKED if name in attributes], unpacked)
    reduced = {name: _eight_bit(np.asarray(attributes[name])) for name in names}
    if any(values is None for values in reduced.values()):
        return attributes
    if all(_is_unsigned(np.asarray(attributes[name]), 1) for name in names):
        return attributes
    return {**attributes, **reduced}


def _to_pcd(attributes: Attributes) -> Attributes:
    names = _channels(attributes)
    if names is None:
        return attributes
    reduced = {name: _eight_bit(np.asarray(attributes[name])) for name in names}
    if any(values is None for values in reduced.values()):
        return attributes
    bits = np.zeros(len(reduced["red"]), np.uint32)
    for name, shift in zip(CHANNELS, (16, 8, 0), strict=True):
        bits |= reduced[name].astype(np.uint32) << np.uint32(shift)
    if ALPHA in reduced:
        bits |= reduced[ALPHA].astype(np.uint32) << np.uint32(24)
        return _replace(attributes, names, {"rgba": bits.view(np.float32)})
    return _replace(attributes, names, {"rgb": bits.view(np.float32)})


_CONVERTERS = {"LAS": _to_las, "PLY": _to_ply, "E57": _to_ply, "PCD": _to_pcd}


def for_format(format_name: str, attributes: Attributes, count: int) -> Attributes:
    """`attributes` of `count` points with their colours in the convention of `format_name`
    (a :class:`hsurf.io.formats.Format` name), as the module docstring describes. Returns the
    same dict when nothing changes, else a new one; the caller's dict is never modified.

    Nothing changes unless every colour attribute is 1-D with `count` rows (the writer then
    reports the one that is not), or when a packed colour stands beside any separate channel
    (which would win is not knowable)."""
    convert = _CONVERTERS.get(format_name)
    present = [name for name in (*CHANNELS, ALPHA, *PACKED) if name in attributes]
    packed = [name for name in present if name in PACKED]
    if convert is None or not present or (packed and len(packed) != len(present)):
        return attributes
    if not all(np.shape(attributes[name]) == (count,) for name in present):
        return attributes
    return convert(attributes)
