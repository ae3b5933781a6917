"""Argument types shared by the commands: argparse refuses a bad value with the option's name."""

from __future__ import annotations

import argparse
import math


def int_at_least(text: str, least: int, expected: str) -> int:
    """`text` as an integer >= `least`; otherwise "expected <expected>, got <text>"."""
    try:
        value = int(text)
    except ValueError:
        value = least - 1
    if value < least:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (threads, batch sizes, counts)."""
    return int_at_least(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    """An integer >= 0 (where 0 turns a feature off)."""
    return int_at_least(text, 0, "a non-negative integer")


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def unit_share(text: str) -> float:
    """A number in [0, 1] (a share)."""
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value
