"""Keeping freed memory inside the training process (glibc's malloc on Linux).

A training step allocates and frees the same few gigabytes of tensors every step. glibc
serves blocks above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and unmaps them
on free, and it trims the top of the heap back to the OS; so the next step touches new pages,
and every first touch of a 4 KiB page is a page fault. On virtual machines a fault costs
several microseconds (about 7 us on the 2-core development machine: a float32 add of two
(89,600, 128) tensors took 83 ms into a new tensor and 5 ms into an existing one).

:func:`retain_freed_memory` switches both off for the rest of the process, so freed blocks
stay in the heap and are reused. The process keeps its peak footprint (a training run's
resident memory stays flat at its high-water mark instead of rising and falling each step).
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["load_glibc", "retain_freed_memory"]

# mallopt parameters, from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: the largest trim threshold mallopt takes (a C int): up to 2 GiB free at the top of the heap
#: stays mapped.
_TRIM_THRESHOLD_MAX = 2**31 - 1


def load_glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (on Linux), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") else None


def retain_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse for the rest of the process.

    Sets ``M_MMAP_MAX = 0`` (large blocks come from the heap, not from separate mappings) and
    ``M_TRIM_THRESHOLD`` to its maximum (the heap is not trimmed). Blocks allocated before
    the call are unaffected. Returns True when both settings were applied; False, changing
    nothing, where the C library is not glibc (macOS, Windows, musl).
    """
    libc = load_glibc()
    if libc is None or not hasattr(libc, "mallopt"):
        return False
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success and 0 on error.
    return bool(libc.mallopt(_M_MMAP_MAX, 0) == 1
                and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_MAX) == 1)
