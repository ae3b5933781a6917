"""``hsurf demo``: the default model on a synthetic LiDAR scan, against PCA and exact normals.

Prints both accuracies against the exact normals, writes the cloud with the model's normals
(oriented towards the sensor) as PLY, and a PNG picture coloured by normal direction.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ._argtypes import positive_int

NAME = "demo"
HELP = "run the default model on a synthetic LiDAR scan"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, default=Path("hsurf-demo.ply"),
                        help="the cloud with normals (default hsurf-demo.ply; any writable "
                             "extension)")
    parser.add_argument("--image", type=Path, default=None,
                        help="PNG picture coloured by normal direction (default: OUTPUT with "
                             "the suffix .png)")
    parser.add_argument("--no-image", action="store_true", help="do not draw the picture")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--per-point", action="store_true",
                        help="one patch per point (the published method; slower) instead of "
                        "fast mode, which the demo uses when the model has a point head")
    parser.add_argument("--threads", type=positive_int, default=None)
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    from .. import io
    from ..demo_scene import lidar_scan, orient_towards, render_normals, save_png
    from ..engine import Engine
    from ..metrics import angle_errors, rmse
    from ..pca import pca_normals

    output = Path(args.output)
    io.check_output(output, normals=True)
    image_path = None if args.no_image else (args.image or output.with_suffix(".png"))
    if image_path is not None:
        folder = image_path.parent if str(image_path.parent) else Path(".")
        if not folder.is_dir():
            from ..io.atomic import no_folder

            raise no_folder(image_path, folder)
    scan = lidar_scan(seed=args.seed)
    print(f"synthetic LiDAR scan: {len(scan.points):,} points with exact normals")
    engine = Engine(model=args.model, threads=args.threads,
                    mode="per-point" if args.per_point else "auto")
    name = engine.metadata.get("hsurf.model_name", "?")
    start = time.perf_counter()
    learned = engine.estimate(scan.points)
    seconds = time.perf_counter() - start
    rows = [(f"hsurf {engine.mode} ({name})", learned, seconds)]
    for k in (16, 32, 64):
        start = time.perf_counter()
        rows.append((f"PCA k={k}", pca_normals(scan.points, k=k, threads=args.threads),
                     time.perf_counter() - start))
    print(f"{'method':<40} {'RMSE deg':>9} {'< 5 deg':>8} {'seconds':>8}")
    for label, normals, secs in rows:
        err = angle_errors(normals, scan.normals)
        print(f"{label:<40} {rmse(err):9.2f} {100 * np.mean(err < 5):7.1f}% {secs:8.2f}")
    oriented = orient_towards(scan.points, learned, scan.sensor)
    io.write(output, scan.points, oriented)
    print(f"wrote {output} (normals oriented towards the sensor)")
    if image_path is not None:
        picture = render_normals(scan.points, oriented)
        with io.atomic_output(image_path) as tmp:
            save_png(picture, tmp, caption=f"hsurf {name}: colour = normal direction "
                                            "(x red, y green, z blue)")
        print(f"wrote {image_path}")
    return 0
