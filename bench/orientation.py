"""Cost of MST orientation (`orient_normals(method="mst")`) against the kNN graph it needs.

A noisy unit sphere of `--points` points with exact outward normals, each flipped at random;
in the same process: scipy's cKDTree k-nearest query of the same points (the graph's edges
alone, the cheapest part of any MST orientation) and hsurf's MST orientation. Prints both
times, their ratio and the share of normals the MST turned outward.

    python bench/orientation.py [--points 1000000] [--k 16] [--repeats 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from hsurf.orient import orient_normals


def flipped_sphere(n: int, seed: int = 9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 3) float64 points within 0.5 % of the unit sphere, their true outward normals and
    the same normals with random signs (both (n, 3) float32)."""
    gen = np.random.default_rng(seed)
    v = gen.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    points = v * (1.0 + 0.005 * gen.normal(size=(n, 1)))
    truth = v.astype(np.float32)
    return points, truth, truth * gen.choice([-1.0, 1.0], size=(n, 1)).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    points, truth, flipped = flipped_sphere(args.points)
    knn, mst, outward = [], [], 0.0
    for _ in range(args.repeats):  # interleaved; the best repeat of each counts
        start = time.perf_counter()
        cKDTree(points).query(points, k=args.k + 1)
        knn.append(time.perf_counter() - start)
        start = time.perf_counter()
        oriented = orient_normals(points, flipped, method="mst", k=args.k)
        mst.append(time.perf_counter() - start)
        outward = float(np.mean(np.einsum("ij,ij->i", oriented, truth) > 0))
    print(f"{args.points:,} points, k = {args.k}, best of {args.repeats}")
    print(f"  kNN query alone (scipy cKDTree):  {min(knn):7.2f} s")
    print(f"  MST orientation (hsurf):          {min(mst):7.2f} s  "
          f"({min(mst) / min(knn):.1f}x the kNN query), {outward:.4%} outward")


if __name__ == "__main__":
    main()
