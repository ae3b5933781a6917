"""Fast mode's adaptive smoothing (`fast_smoothing_min`) against the fixed k, same predictions.

For each cloud, fast mode (the shipped model, default coverage, no smoothing) merges the
normals of every point once; the same merged normals are then smoothed with the fixed k
(`--k`, default 128: fast mode's default) and adaptively with each `--min-k`, so the rows
differ only in the smoothing. Clouds: the PCPNet-format shapes 151A_100k_0 and its noisy
variant 151A_100k_0005 from ../shared/data (never trained on), `hsurf demo`'s synthetic LiDAR
scan, and with `--tuning N` the first N clouds of the tuning split. Prints each cloud's RMSE
against its exact normals (degrees, every point), its median local noise, and each adaptive
smoothing's time as a ratio to the fixed k's in the same process. An accuracy bench first.

    python bench/adaptive_smoothing.py [--k 128] [--min-k 8 16 32] [--tuning 0] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf
from hsurf.metrics import angle_errors, rmse

from _data import SHARED_DATA


def clouds(tuning: int):
    """(name, points, exact normals) of each benchmark cloud."""
    from hsurf.demo_scene import lidar_scan
    from hsurf.training.data.pcpnet import read_shape

    folder = SHARED_DATA / "pcpnet_format"
    for name in ("151A_100k_0", "151A_100k_0005"):
        if (folder / f"{name}.xyz").is_file():
            shape = read_shape(folder, name)
            yield name, shape.points, shape.normals
    scan = lidar_scan()
    yield "demo LiDAR scan", scan.points, scan.normals
    if tuning:
        from hsurf.training.dataset import DataConfig, tuning_clouds

        shapes = (tuning + 5) // 6
        for item in tuning_clouds(DataConfig(data_dir=str(SHARED_DATA)), shapes=shapes)[:tuning]:
            yield f"tuning {item.shape} {item.variant}", item.points, item.normals


def timed_smoothing(cloud: hsurf.Cloud, merged: np.ndarray, k: int,
                    min_k: int) -> tuple[np.ndarray, float]:
    """The smoothed normals and the seconds the smoothing took."""
    start = time.perf_counter()
    result = hsurf.smooth_normals(cloud, merged, k=k, min_k=min_k)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=hsurf.engine.DEFAULT_FAST_SMOOTHING)
    parser.add_argument("--min-k", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--tuning", type=int, default=0, metavar="N",
                        help="also the first N clouds of the tuning split (6 per shape)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    engine = hsurf.Engine(threads=args.threads, mode="fast", fast_smoothing=0)
    print(f"model {engine.metadata.get('hsurf.model_name')}, fixed k = {args.k}, "
          f"{args.threads} thread(s)")
    header = f"{'cloud':44s} {'points':>8s} {'noise':>6s} {'k=' + str(args.k):>7s}"
    header += "".join(f" {'min ' + str(m):>7s}" for m in args.min_k)
    header += "   time ratio" + "".join(f" {'min ' + str(m):>7s}" for m in args.min_k)
    print(header)
    totals = np.zeros(1 + len(args.min_k))
    ratios: list[list[float]] = []
    count = 0
    for name, points, exact in clouds(args.tuning):
        cloud = hsurf.Cloud(points, threads=args.threads)
        merged = engine.estimate(cloud)
        fixed, base = timed_smoothing(cloud, merged, args.k, 0)
        errors = [rmse(angle_errors(fixed, exact))]
        ratios.append([])
        for min_k in args.min_k:
            smoothed, seconds = timed_smoothing(cloud, merged, args.k, min_k)
            errors.append(rmse(angle_errors(smoothed, exact)))
            ratios[-1].append(seconds / base)
        noise = float(np.median(hsurf.local_noise(cloud)))
        totals += errors
        count += 1
        print(f"{name:44s} {len(points):8,d} {noise:6.3f} "
              + " ".join(f"{e:7.3f}" for e in errors) + " " * 13
              + " ".join(f"{r:7.2f}" for r in ratios[-1]), flush=True)
    print(f"{'mean (time: median)':44s} {'':8s} {'':6s} "
          + " ".join(f"{t / count:7.3f}" for t in totals) + " " * 13
          + " ".join(f"{r:7.2f}" for r in np.median(ratios, axis=0)))


if __name__ == "__main__":
    main()
