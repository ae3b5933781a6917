"""hsurf.training.memory.retain_freed_memory: glibc keeps large freed blocks in the heap."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from hsurf.commands import train as train_command
from hsurf.training.memory import load_glibc


def _is_glibc() -> bool:
    libc = load_glibc()
    return libc is not None and hasattr(libc, "mallinfo2")  # mallinfo2: glibc >= 2.33


# Runs in a child process (the setting lasts for the whole process): allocates and frees a
# 64 MiB block (above glibc's largest mmap threshold, 32 MiB) and reports the number of
# mmapped blocks and the heap size, from mallinfo2, around it.
_PROBE = """
import ctypes, json, sys
from hsurf.training.memory import retain_freed_memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
before = libc.mallinfo2()
block = libc.malloc(64 << 20)
during = libc.mallinfo2()
libc.free(block)
after = libc.mallinfo2()
print(json.dumps({"applied": applied, "mmapped_new": during.hblks - before.hblks,
                  "heap_grew": during.arena - before.arena,
                  "heap_after_free": after.arena - before.arena}))
"""


def _probe(variant: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE, variant], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.skipif(not _is_glibc(), reason="glibc's malloc only (Linux with glibc >= 2.33)")
def test_large_blocks_stay_in_the_heap_after_free() -> None:
    system = _probe("system")
    assert system["mmapped_new"] == 1, system  # glibc's default: a separate mapping
    assert system["heap_grew"] < 60 << 20, system

    retained = _probe("retain")
    assert retained["applied"] is True
    assert retained["mmapped_new"] == 0, retained
    # The heap grows by the block, less what its top already had free.
    assert retained["heap_grew"] >= 60 << 20, retained
    assert retained["heap_after_free"] >= 60 << 20, retained  # not trimmed: reused next time


@pytest.mark.skipif(_is_glibc(), reason="checks the fallback where the C library is not glibc")
def test_no_effect_without_glibc() -> None:
    from hsurf.training.memory import retain_freed_memory

    assert retain_freed_memory() is False  # and changes nothing


def test_train_command_retains_by_default_and_can_opt_out() -> None:
    parser = argparse.ArgumentParser()
    train_command.add_arguments(parser)
    assert parser.parse_args(["--run-dir", "r"]).retain_freed_memory is True
    assert parser.parse_args(["--run-dir", "r", "--no-retain-freed-memory"]) \
        .retain_freed_memory is False
