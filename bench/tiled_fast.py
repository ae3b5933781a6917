"""Fast mode tile by tile (``hsurf.scene.estimate_tiled``) against fast mode in memory.

In fast mode each tile chooses its own seeds and smooths over its own points plus their
nearest points in the halo, so tiled normals are close to the in-memory ones but not equal
(per-point mode is exact; ``tests/test_scene.py`` checks that). This measures how close, on
``hsurf demo``'s synthetic LiDAR scan, which has exact normals. In one process it prints,
for the in-memory run and each tile size: the RMSE against the exact normals (degrees), the
median and 99th percentile angle to the in-memory normals, and the time as a ratio to the
in-memory run.

    python bench/tiled_fast.py [--model M] [--tiles 19 9.6] [--threads 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf
from hsurf.demo_scene import lidar_scan
from hsurf.metrics import angle_errors, rmse
from hsurf.scene import estimate_tiled


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="ONNX model (default: the shipped one)")
    parser.add_argument("--tiles", type=float, nargs="+", default=[19.0, 9.6],
                        help="tile sides in metres (the scan reaches 40 m from its sensor)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="seed of the scan's range noise")
    args = parser.parse_args()
    scan = lidar_scan(seed=args.seed)
    engine = hsurf.Engine(args.model, threads=args.threads, mode="fast")
    name = engine.metadata.get("hsurf.model_name", "?")
    start = time.perf_counter()
    reference = engine.estimate(scan.points)
    base_seconds = time.perf_counter() - start
    print(f"{len(scan.points):,} points (hsurf demo's scan, seed {args.seed}); {name}, fast mode "
          f"(coverage {engine.fast_coverage}, smoothing {engine.fast_smoothing} "
          f"{engine.fast_smoothing_fit}), {args.threads} thread(s)")
    print(f"{'run':>14s} {'RMSE deg':>9s} {'median vs mem':>14s} {'p99 vs mem':>11s} "
          f"{'time ratio':>11s}")
    print(f"{'in memory':>14s} {rmse(angle_errors(reference, scan.normals)):9.2f} "
          f"{0.0:14.3f} {0.0:11.3f} {1.0:11.2f}")
    for side in args.tiles:
        start = time.perf_counter()
        tiled = estimate_tiled(engine, scan.points, tile_size=side)
        seconds = time.perf_counter() - start
        apart = angle_errors(tiled, reference)
        print(f"{f'{side:g} m tiles':>14s} {rmse(angle_errors(tiled, scan.normals)):9.2f} "
              f"{np.nanmedian(apart):14.3f} {np.nanpercentile(apart, 99):11.3f} "
              f"{seconds / base_seconds:11.2f}")


if __name__ == "__main__":
    main()
