"""Cost of fast mode's smoothing: fast mode with and without it on the same cloud, one process.

On a KITTI scan (../shared/data/lidar, else a generated height field) and the shipped model,
every repeat runs each setting once, interleaved, and the best repeat counts (the machine may
be shared). Prints seconds and points/s per setting and each one's time as a ratio to
``fast_smoothing=0`` (fast mode without smoothing), so the ratio is the smoothing's cost; each
k runs with each ``--fit`` (default: the linear fit and the weighted mean).

    python bench/smoothing.py [--smoothing 0 64 128] [--fit linear constant] [--repeats 3]
        [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf

from _data import SHARED_DATA


def scan(limit: int) -> tuple[np.ndarray, str]:
    """(n, 3) float64 points of one KITTI scan, else a generated height field."""
    scans = sorted((SHARED_DATA / "lidar").glob("kitti_*.bin"))
    if scans:
        xyz = np.fromfile(scans[0], dtype=np.float32).reshape(-1, 4)[:limit, :3]
        return xyz.astype(np.float64), scans[0].name
    gen = np.random.default_rng(0)
    xy = gen.uniform(0, 100, size=(limit, 2))
    z = 2 * np.sin(xy[:, 0] / 7) * np.cos(xy[:, 1] / 11) + 0.02 * gen.normal(size=limit)
    return np.column_stack([xy, z]), "generated height field (../shared/data absent)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoothing", type=int, nargs="+", default=[0, 64, 128])
    parser.add_argument("--fit", nargs="+", choices=["linear", "constant"],
                        default=["linear", "constant"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--points", type=int, default=130_000)
    args = parser.parse_args()
    settings = [(0, "-")] + [(k, fit) for k in sorted(set(args.smoothing) - {0})
                             for fit in args.fit]
    points, source = scan(args.points)
    cloud = hsurf.Cloud(points, threads=args.threads)
    cloud.knn([0], 1)  # the KD-tree is built once, outside the timings
    engines = {(k, fit): hsurf.Engine(threads=args.threads, mode="fast", fast_smoothing=k,
                                      fast_smoothing_fit="linear" if k == 0 else fit)
               for k, fit in settings}
    best = dict.fromkeys(settings, float("inf"))
    for _ in range(args.repeats):
        for k, engine in engines.items():
            start = time.perf_counter()
            engine.estimate(cloud)
            best[k] = min(best[k], time.perf_counter() - start)
    print(f"{len(points):,} points ({source}), {args.threads} threads, best of {args.repeats}")
    for k, fit in settings:
        seconds = best[k, fit]
        print(f"fast_smoothing={k:<4d} fit {fit:<8s} {seconds:8.2f} s "
              f"{len(points) / seconds:9.0f} points/s"
              f"   time / no smoothing = {seconds / best[0, '-']:.3f}")


if __name__ == "__main__":
    main()
