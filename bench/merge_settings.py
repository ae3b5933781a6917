"""Fast mode's merge and smoothing settings compared on the tuning split (not validation).

For each cloud of :func:`hsurf.training.dataset.tuning_clouds`, seeds are placed among the
queries' 256 nearest points the way fast mode places them (a Python copy of
cpp/src/fast_mode.cpp's passes, so coverage 1, 2 and 3 share their first seeds), and the
network runs once on every seed's patch (also on the patch turned 180 degrees about its normal
axis). Every setting below then merges and smooths those same predictions, so the rows differ
only in the setting. Prints each variant's RMSE at the queries (degrees, mean over shapes)
and the average; the first row is fast mode's default.

    python bench/merge_settings.py [--shapes 4] [--clouds N] [--model M]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable

import numpy as np

import hsurf
from hsurf.metrics import angle_errors, rmse

from _data import SHARED_DATA

SUPPORT_K = 256
TURNED = np.array([-1.0, -1.0, 1.0], dtype=np.float32)  # 180 degrees about the patch z axis
Weight = Callable[[np.ndarray, np.ndarray], np.ndarray]


def place_seeds(cloud: hsurf.Cloud, support: np.ndarray, reach: int, coverage: int,
                gen: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Seeds (S,) int64 and the pass (S,) that chose each: pass c covers every point c + 1 times."""
    nbr, _ = cloud.knn(support, reach)
    slot = np.full(len(cloud), -1, dtype=np.int64)
    slot[support] = np.arange(len(support))
    covered = np.zeros(len(support), dtype=np.int64)
    chosen = np.zeros(len(support), dtype=bool)
    order = gen.permutation(len(support))
    seeds, passes = [], []
    for step in range(coverage):
        for i in order:
            if covered[i] > step or chosen[i]:
                continue
            chosen[i] = True
            seeds.append(support[i])
            passes.append(step)
            inside = slot[nbr[i]]
            covered[inside[inside >= 0]] += 1
    return np.asarray(seeds, dtype=np.int64), np.asarray(passes)


def predict(session, patches: np.ndarray, rotations: np.ndarray, turned: bool
            ) -> tuple[np.ndarray, np.ndarray]:
    """World-frame normals (S, M, 3) (the seed head's at j = 0) and point weights (S, M)."""
    flip = TURNED if turned else np.ones(3, dtype=np.float32)
    normals, weights = [], []
    for start in range(0, len(patches), 64):
        seed, weight, points = session.run(None, {"patches": patches[start:start + 64] * flip})
        points = points.copy()
        points[:, 0] = seed
        normals.append(np.einsum("bij,bmj->bmi", rotations[start:start + 64], points * flip))
        weights.append(weight)
    return np.concatenate(normals), np.concatenate(weights)


def merge(n: int, neighbours: np.ndarray, normals: np.ndarray, weights: np.ndarray
          ) -> np.ndarray:
    """(n, 3) sign-free weighted means (principal eigenvector of sum w n n^T); NaN if none."""
    idx, w, v = neighbours.reshape(-1), weights.reshape(-1), normals.reshape(-1, 3)
    acc = np.zeros((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            acc[:, a, b] = acc[:, b, a] = np.bincount(idx, weights=w * v[:, a] * v[:, b],
                                                      minlength=n)
    out = np.full((n, 3), np.nan, dtype=np.float32)
    known = np.trace(acc, axis1=1, axis2=2) > 0
    out[known] = np.linalg.eigh(acc[known])[1][:, :, 2]
    return out


def falloff(a: float) -> Weight:
    return lambda t, net: np.exp(-a * t * t)


@dataclasses.dataclass(frozen=True)
class Setting:
    coverage: int = 2
    turned: bool = False  # also merge each patch's turned copy
    weight: Weight = falloff(2.0)  # merge weight of (d / r, the network's point weight)
    k: int = 128  # smoothing neighbours (0: none)
    angle_scale: float = 0.1
    passes: int = 1  # smoothing passes


SETTINGS = {
    "default (coverage 2, a = 2, k 128)": Setting(),
    "no smoothing": Setting(k=0),
    "coverage 1": Setting(coverage=1),
    "coverage 3": Setting(coverage=3),
    "merge a = 0": Setting(weight=falloff(0.0)),
    "merge a = 1": Setting(weight=falloff(1.0)),
    "merge a = 4": Setting(weight=falloff(4.0)),
    "x network weight": Setting(weight=lambda t, net: np.exp(-2 * t * t) * net),
    "x sqrt network weight": Setting(
        weight=lambda t, net: np.exp(-2 * t * t) * np.sqrt(np.maximum(net, 0))),
    "angle scale 0.05": Setting(angle_scale=0.05),
    "angle scale 0.2": Setting(angle_scale=0.2),
    "k 192": Setting(k=192),
    "k 256": Setting(k=256),
    "smoothed twice": Setting(passes=2),
    "k 64 three times": Setting(k=64, passes=3),
    "with turned copy": Setting(turned=True),
}


def main() -> None:
    import onnxruntime as ort

    from hsurf.training.dataset import VARIANTS, DataConfig, tuning_clouds

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=4)
    parser.add_argument("--clouds", type=int, default=None, help="only the first N clouds")
    parser.add_argument("--model", help="ONNX model (default: the shipped one)")
    args = parser.parse_args()
    model = args.model or hsurf.Engine().model_path
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    patch_size = session.get_inputs()[0].shape[1]
    reach = session.get_outputs()[2].shape[1]
    items = tuning_clouds(DataConfig(data_dir=str(SHARED_DATA)), shapes=args.shapes)
    items = items[:args.clouds]
    gen = np.random.default_rng(0)
    errors: dict[str, dict[str, list[float]]] = {name: {} for name in SETTINGS}
    start = time.perf_counter()
    for item in items:
        cloud = hsurf.Cloud(item.points, threads=1)
        queries = np.asarray(item.queries, dtype=np.int64)
        support = np.unique(cloud.knn(queries, SUPPORT_K)[0])
        seeds, passes = place_seeds(cloud, support, reach, 3, gen)
        patches, rotations, _, neighbours = cloud.patches(seeds, patch_size, True)
        neighbours = neighbours[:, :reach]
        distance = np.linalg.norm(patches[:, :reach], axis=2)
        relative = distance / distance[:, -1:]
        runs = [predict(session, patches, rotations, False)]
        if any(s.turned for s in SETTINGS.values()):
            runs.append(predict(session, patches, rotations, True))
        truth = item.normals[queries]
        for name, setting in SETTINGS.items():
            k, scale = setting.k, setting.angle_scale
            use = passes < setting.coverage
            chosen = runs[:2] if setting.turned else runs[:1]
            merged = merge(len(cloud),
                           np.concatenate([neighbours[use]] * len(chosen)),
                           np.concatenate([r[0][use] for r in chosen]),
                           np.concatenate([setting.weight(relative[use], r[1][use])
                                           for r in chosen]))
            for _ in range(setting.passes - 1):
                again = np.full_like(merged, np.nan)
                again[support] = hsurf.smooth_normals(cloud, merged, k, support, scale)
                merged = again
            normals = (merged[queries] if k == 0
                       else hsurf.smooth_normals(cloud, merged, k, queries, scale))
            errors[name].setdefault(item.variant, []).append(rmse(angle_errors(normals, truth)))
    variants = [v for v in VARIANTS if v in errors[next(iter(SETTINGS))]]
    print(f"tuning split: {len(items)} clouds ({args.shapes} synthetic shapes x variants), "
          f"{len(items[0].queries)} queries each; {time.perf_counter() - start:.0f} s")
    print(f"{'setting':36s}" + "".join(f"{v:>12s}" for v in variants) + f"{'average':>10s}")
    for name in SETTINGS:
        cols = [float(np.mean(errors[name][v])) for v in variants]
        print(f"{name:36s}" + "".join(f"{c:12.2f}" for c in cols) + f"{np.mean(cols):10.3f}")


if __name__ == "__main__":
    main()
