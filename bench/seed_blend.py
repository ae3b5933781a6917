"""Fast mode blended with the seed head at requested points: accuracy at query points.

For each cloud of the tuning split (:func:`hsurf.training.dataset.tuning_clouds`, neither
training nor validation data) or, with ``--validation``, the model card's held-out split, the
engine estimates the cloud's query points twice with ``indices``: fast mode (the default
settings) and per-point mode (one patch per query, the seed head). Each row blends the two
normals at every query as (1 - s) fast + s seed (the seed normal's sign aligned to the fast
one first), s = the seed head's share, and scores the blend; s = 0 is fast mode, s = 1
per-point mode. Prints each variant's RMSE (degrees, mean over shapes), the average and its
ratio to PCA k=128 at the same points, and the time of each mode.

    python bench/seed_blend.py [--shares 0 0.25 0.33 0.5 1] [--shapes 4] [--validation]
                               [--model M] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hsurf
from hsurf.engine import blend_normals
from hsurf.metrics import angle_errors, rmse

from _data import SHARED_DATA
from _table import print_variant_table


def main() -> None:
    from hsurf.training.dataset import VARIANTS, DataConfig, tuning_clouds, validation_clouds

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.25, 0.33, 0.5, 1.0])
    parser.add_argument("--shapes", type=int, default=4, help="tuning split's synthetic shapes")
    parser.add_argument("--validation", action="store_true",
                        help="score the model card's held-out split instead of the tuning split")
    parser.add_argument("--model", help="ONNX model (default: the shipped one)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if not (SHARED_DATA / "pcpnet_format").is_dir():
        parser.error(f"needs {SHARED_DATA / 'pcpnet_format'}")
    data = DataConfig(data_dir=str(SHARED_DATA))
    items = (validation_clouds(data) if args.validation
             else tuning_clouds(data, shapes=args.shapes))
    fast = hsurf.Engine(args.model, threads=args.threads, mode="fast")
    per_point = hsurf.Engine(args.model, threads=args.threads, mode="per-point")
    rows: dict[str, dict[str, list[float]]] = {f"share {s:g}": {} for s in args.shares}
    pca: dict[str, list[float]] = {}
    seconds = {"fast": 0.0, "per-point": 0.0}
    for item in items:
        cloud = hsurf.Cloud(item.points, threads=args.threads)
        cloud.knn([0], 1)  # the KD-tree is built once, outside the timings
        queries = np.asarray(item.queries, dtype=np.int64)
        truth = item.normals[queries]
        t0 = time.perf_counter()
        fast_normals = fast.estimate(cloud, indices=queries)
        t1 = time.perf_counter()
        seed_normals = per_point.estimate(cloud, indices=queries)
        seconds["fast"] += t1 - t0
        seconds["per-point"] += time.perf_counter() - t1
        for share in args.shares:
            rows[f"share {share:g}"].setdefault(item.variant, []).append(
                rmse(angle_errors(blend_normals(fast_normals, seed_normals, share), truth)))
        pca.setdefault(item.variant, []).append(
            rmse(angle_errors(hsurf.pca_normals(cloud, k=128, indices=queries), truth)))
    variants = [v for v in VARIANTS if v in pca]
    base = float(np.mean([np.mean(pca[v]) for v in variants]))
    split = "validation split" if args.validation else f"tuning split ({args.shapes} shapes)"
    print(f"{split}: {len(items)} clouds, {len(items[0].queries)} queries each, "
          f"{args.threads} threads; fast mode {seconds['fast']:.0f} s, per-point mode "
          f"{seconds['per-point']:.0f} s; RMSE degrees per variant (mean over shapes)")
    print_variant_table({**rows, "PCA k=128": pca}, variants, header="seed share",
                        average_digits=3,
                        suffix=lambda label, average: f"   / PCA k=128 = {average / base:.3f}")


if __name__ == "__main__":
    main()
