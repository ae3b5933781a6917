"""Array conversion with errors that name the argument (it imports only hsurf.errors, so
that any module can use it)."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_real(value: object, name: str, dtype: type = np.float64) -> np.ndarray:
    """`value` as a new array of `dtype`; InputError naming `name` unless it holds real
    numbers (strings, complex numbers, objects and bools are refused)."""
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise InputError(f"{name} must be an array of numbers ({exc})") from None
    if array.dtype.kind == "O":  # Python numbers (Fraction, Decimal, big ints) convert
        try:
            return array.astype(dtype)
        except (TypeError, ValueError, OverflowError):
            pass
    if array.dtype.kind not in "iuf":
        raise InputError(f"{name} must be real numbers, not dtype {array.dtype}")
    return array.astype(dtype)
