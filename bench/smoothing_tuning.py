"""Accuracy of fast mode's smoothing per k, on the tuning split (not the validation split).

How the default ``fast_smoothing`` was chosen. For each cloud of
:func:`hsurf.training.dataset.tuning_clouds`, fast mode (the shipped model, the default
coverage, no smoothing) merges normals once over the query points' 256 nearest points; the
same merged normals are then smoothed at the queries with each k, so the rows differ only in k.
Prints each variant's RMSE (degrees, mean over shapes) and the average per k and fit
(``--fit linear constant``: the smoothing's linear fit, the default, and its weighted mean).
``--every-point`` merges and scores every point of each cloud instead (far less sampling noise
than 100 queries, about 40 s per cloud on 2 threads).

    python bench/smoothing_tuning.py [--k 0 32 64 96 128] [--fit linear constant] [--shapes 4]
        [--model M] [--every-point]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf
from hsurf.metrics import angle_errors, rmse

from _data import SHARED_DATA
from _table import print_variant_table


def main() -> None:
    from hsurf.training.dataset import VARIANTS, DataConfig, tuning_clouds

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, nargs="+", default=[0, 32, 64, 96, 128])
    parser.add_argument("--fit", nargs="+", choices=["linear", "constant"], default=["linear"])
    parser.add_argument("--shapes", type=int, default=4)
    parser.add_argument("--model", help="ONNX model (default: the shipped one)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--every-point", action="store_true",
                        help="merge and score every point of each cloud, not only the queries")
    args = parser.parse_args()
    support_k = 2 * max(max(args.k), 128)
    items = tuning_clouds(DataConfig(data_dir=str(SHARED_DATA)), shapes=args.shapes)
    engine = hsurf.Engine(args.model, threads=args.threads, mode="fast", fast_smoothing=0)
    rows = [(0, "-")] if 0 in args.k or 1 in args.k else []
    rows += [(k, fit) for k in args.k if k > 1 for fit in args.fit]
    errors: dict[tuple[int, str], dict[str, list[float]]] = {row: {} for row in rows}
    start = time.perf_counter()
    for item in items:
        cloud = hsurf.Cloud(item.points, threads=args.threads)
        if args.every_point:
            queries = np.arange(len(item.points), dtype=np.int64)
            merged = engine.estimate(cloud)
        else:
            queries = np.asarray(item.queries, dtype=np.int64)
            neighbours, _ = cloud.knn(queries, min(support_k, len(item.points)))
            support = np.unique(neighbours.reshape(-1))
            merged = np.full((len(item.points), 3), np.nan, dtype=np.float32)
            merged[support] = engine.estimate(cloud, indices=support)
        truth = item.normals[queries]
        for k, fit in rows:
            normals = merged[queries] if k <= 1 else hsurf.smooth_normals(
                cloud, merged, k=k, indices=queries, fit=fit)
            errors[k, fit].setdefault(item.variant, []).append(rmse(angle_errors(normals, truth)))
    scored = "every point" if args.every_point else f"{len(items[0].queries)} queries"
    print(f"tuning split: {args.shapes} synthetic shapes x {len(VARIANTS)} variants, "
          f"{scored} of each; fast_coverage {engine.fast_coverage}; "
          f"{time.perf_counter() - start:.0f} s")
    print_variant_table({f"{k:5d}{fit:>9s}": errors[k, fit] for k, fit in rows}, list(VARIANTS),
                        header=f"{'k':>5s}{'fit':>9s}", label_width=14, width=13,
                        average_digits=3)


if __name__ == "__main__":
    main()
