"""Accuracy and cost of fast mode's coverage: the shipped model at several `fast_coverage`s.

On the synthetic LiDAR scan of ``hsurf demo`` (exact normals, never used in training), every
repeat runs each coverage once, interleaved, and the best repeat counts (the machine may be
shared). Prints the RMSE against the exact normals, points/s and each coverage's time as a
ratio to coverage 1. With ``--validation`` (needs ../shared/data for its PCPNet shape) it also
runs the engine on the query points of the training run's held-out split (the model card's
split: each variant's queries, estimated with ``indices``, so fast mode covers their
neighbourhoods only) and prints each variant's RMSE, the average and its ratio to PCA k=128 on
the same points. With ``--tuning N`` it runs fast mode on the whole of each of the first N
clouds of the tuning split (:func:`hsurf.training.dataset.tuning_clouds`, neither training nor
validation data) and scores every point, as the model card's first table does, with each
coverage's total time as a ratio to the first coverage listed.

    python bench/fast_coverage.py [--model M] [--coverage 1 2 3] [--demo-repeats 2]
                                  [--threads 2] [--validation] [--tuning N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf
from hsurf.demo_scene import lidar_scan
from hsurf.metrics import angle_errors, rmse

from _data import SHARED_DATA
from _table import print_variant_table


def demo_scan(model: str | None, coverages: list[int], repeats: int, threads: int) -> None:
    scan = lidar_scan()
    cloud = hsurf.Cloud(scan.points, threads=threads)
    cloud.knn([0], 1)  # the KD-tree is built once, outside the timings
    engines = {c: hsurf.Engine(model, threads=threads, mode="fast", fast_coverage=c)
               for c in coverages}
    best = dict.fromkeys(coverages, float("inf"))
    error = {}
    for _ in range(repeats):
        for c, engine in engines.items():
            start = time.perf_counter()
            normals = engine.estimate(cloud)
            best[c] = min(best[c], time.perf_counter() - start)
            error[c] = rmse(angle_errors(normals, scan.normals))
    n = len(scan.points)
    print(f"demo scan: {n:,} points, {threads} threads, best of {repeats}")
    for c in coverages:
        print(f"fast_coverage={c}  RMSE {error[c]:5.2f} deg  {best[c]:7.2f} s "
              f"{n / best[c]:7.0f} points/s   time / coverage 1 = {best[c] / best[1]:.2f}")


def validation(model: str | None, coverages: list[int], threads: int) -> None:
    from hsurf.training.dataset import VARIANTS, DataConfig, validation_clouds

    items = validation_clouds(DataConfig(data_dir=str(SHARED_DATA)))
    engines = {c: hsurf.Engine(model, threads=threads, mode="fast", fast_coverage=c)
               for c in coverages}
    errors: dict[object, dict[str, list[float]]] = {}
    for item in items:
        cloud = hsurf.Cloud(item.points, threads=threads)
        truth = item.normals[item.queries]
        rows = {c: engine.estimate(cloud, indices=item.queries) for c, engine in engines.items()}
        rows["PCA k=128"] = hsurf.pca_normals(cloud, k=128, indices=item.queries)
        for key, normals in rows.items():
            per_variant = errors.setdefault(key, {})
            per_variant.setdefault(item.variant, []).append(rmse(angle_errors(normals, truth)))
    shapes = len({item.shape for item in items})
    print(f"validation split: {shapes} shapes x {len(VARIANTS)} variants, queries per shape "
          "as in the model card; RMSE degrees per variant (mean over shapes)")
    base = np.mean([np.mean(v) for v in errors["PCA k=128"].values()])
    rows = {key if isinstance(key, str) else f"fast_coverage={key}": per_variant
            for key, per_variant in errors.items()}
    print_variant_table(rows, list(VARIANTS),
                        suffix=lambda label, average: f"   / PCA k=128 = {average / base:.3f}")


def tuning(model: str | None, coverages: list[int], clouds: int, threads: int) -> None:
    from hsurf.training.dataset import VARIANTS, DataConfig, tuning_clouds

    items = tuning_clouds(DataConfig(data_dir=str(SHARED_DATA)))[:clouds]
    engines = {c: hsurf.Engine(model, threads=threads, mode="fast", fast_coverage=c)
               for c in coverages}
    errors: dict[int, dict[str, list[float]]] = {c: {} for c in coverages}
    seconds = dict.fromkeys(coverages, 0.0)
    for item in items:
        cloud = hsurf.Cloud(item.points, threads=threads)
        cloud.knn([0], 1)  # the KD-tree is built once, outside the timings
        for c, engine in engines.items():
            start = time.perf_counter()
            normals = engine.estimate(cloud)
            seconds[c] += time.perf_counter() - start
            errors[c].setdefault(item.variant, []).append(
                rmse(angle_errors(normals, item.normals)))
    variants = [name for name in VARIANTS if name in errors[coverages[0]]]
    print(f"tuning split: first {len(items)} clouds, every point, {threads} threads; RMSE "
          "degrees per variant (mean over shapes)")
    ratios = {f"fast_coverage={c}": seconds[c] / seconds[coverages[0]] for c in coverages}
    print_variant_table(
        {f"fast_coverage={c}": errors[c] for c in coverages}, variants, average_digits=3,
        suffix=lambda label, average: f"   time / coverage {coverages[0]} = {ratios[label]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="ONNX model (default: the shipped one)")
    parser.add_argument("--coverage", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--demo-repeats", type=int, default=2, help="0: skip the demo scan")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--validation", action="store_true",
                        help="also score the held-out split (needs ../shared/data)")
    parser.add_argument("--tuning", type=int, default=0, metavar="N",
                        help="also score every point of the first N tuning clouds (6 per shape)")
    args = parser.parse_args()
    if args.demo_repeats:  # coverage 1 is the baseline of the time ratio
        demo_scan(args.model, sorted(set(args.coverage) | {1}), args.demo_repeats, args.threads)
    if args.validation:
        if not (SHARED_DATA / "pcpnet_format").is_dir():
            parser.error(f"--validation needs {SHARED_DATA / 'pcpnet_format'}")
        validation(args.model, sorted(set(args.coverage)), args.threads)
    if args.tuning:
        tuning(args.model, sorted(set(args.coverage)), args.tuning, args.threads)


if __name__ == "__main__":
    main()
