"""The engine mode a command runs, shared by ``hsurf normals`` and ``hsurf eval``."""

from __future__ import annotations

import sys


def resolve_mode(requested: str, has_fast_mode: bool, quiet: bool) -> str:
    """'fast' or 'per-point' for the `requested` --mode: 'auto' is fast when the model has a
    patch-to-patch head; 'fast' with a model without one runs per-point mode, with a note on
    stderr (unless `quiet`)."""
    if requested == "fast" and not has_fast_mode:
        if not quiet:
            print("hsurf: note: this model has no patch-to-patch head; --fast runs per-point "
                  "mode", file=sys.stderr)
        return "per-point"
    if requested == "auto":
        return "fast" if has_fast_mode else "per-point"
    return requested
