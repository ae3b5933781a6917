"""Per-variant RMSE tables, as the accuracy benches print them."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np


def print_variant_table(
    rows: Mapping[str, Mapping[str, Sequence[float]]],
    variants: Sequence[str],
    header: str = "",
    label_width: int = 16,
    width: int = 12,
    average_digits: int = 2,
    suffix: Callable[[str, float], str] = lambda label, average: "",
) -> dict[str, float]:
    """Print one row per label: each variant's mean RMSE (degrees) and their average.

    ``rows`` maps a row label to variant -> the per-shape RMSEs; ``suffix(label, average)`` is
    appended to the row. Returns label -> average.
    """
    print(f"{header:{label_width}s}" + "".join(f"{name:>{width}s}" for name in variants)
          + f"{'average':>10s}")
    averages = {}
    for label, per_variant in rows.items():
        cols = [float(np.mean(per_variant[name])) for name in variants]
        averages[label] = float(np.mean(cols))
        print(f"{label:{label_width}s}" + "".join(f"{c:{width}.2f}" for c in cols)
              + f"{averages[label]:10.{average_digits}f}" + suffix(label, averages[label]))
    return averages
