"""A 1M-point LiDAR scene: fast mode end to end through the CLI, per-point mode, Open3D PCA.

The scene is real KITTI scans from ../shared/data/lidar placed side by side (a generated
surface when the data is absent), written as a LAS file. In the same run:
- `hsurf normals scene.las -o out.las --fast` as a subprocess: wall seconds (read, normals,
  write LAS), points/s and peak RSS;
- per-point mode through the Python API on a random sample of the points (running it on all
  1M points takes hours on 2 cores): points/s and the time it would take for the scene;
- PCA: hsurf's native PCA (k = 32) and Open3D's estimate_normals (KNN 32) when Open3D is
  installed (PyPI open3d-cpu), each in a subprocess: seconds and peak RSS.

    python bench/scene.py [--model M] [--points 1000000] [--sample 2000] [--threads 2]
                          [--fast-coverage 1 2] [--no-per-point]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import hsurf
from hsurf.engine import DEFAULT_FAST_COVERAGE

from _data import million_point_scene

_CHILD = """
import json, sys, time
import numpy as np
kind, path, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
points = np.load(path)
start = time.perf_counter()
if kind == "open3d":
    import open3d as o3d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(32))
    normals = np.asarray(pcd.normals)
else:
    import hsurf
    normals = hsurf.pca_normals(points, k=32, threads=threads)
seconds = time.perf_counter() - start
print(json.dumps({"seconds": seconds, "peak": vm_hwm(), "n": len(normals)}))
"""

# Peak RSS of this process: VmHWM starts afresh at exec (ru_maxrss would inherit the parent's).
_VM_HWM = """
def vm_hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0
"""

_CLI = _VM_HWM + """
import sys
from hsurf.cli import main
code = main(sys.argv[1:])
print("VMHWM", vm_hwm(), file=sys.stderr)
sys.exit(code)
"""
_CHILD = _VM_HWM + _CHILD


def cli_run(arguments: list[str]) -> tuple[float, int, subprocess.CompletedProcess]:
    """Runs ``hsurf ARGUMENTS`` in a child; returns wall seconds, its peak RSS (bytes) and the
    completed process."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _CLI, *arguments], capture_output=True,
                          text=True)
    seconds = time.perf_counter() - start
    peaks = [int(line.split()[1]) for line in done.stderr.splitlines()
             if line.startswith("VMHWM ")]
    return seconds, (peaks[-1] if peaks else 0), done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--sample", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fast-coverage", type=int, nargs="+",
                        default=[DEFAULT_FAST_COVERAGE], metavar="N",
                        help="fast-mode coverage values to run the CLI with (default: "
                        f"{DEFAULT_FAST_COVERAGE}, the engine default)")
    parser.add_argument("--no-per-point", action="store_true",
                        help="skip the per-point sample")
    args = parser.parse_args()

    points, what = million_point_scene(args.points)
    engine = hsurf.Engine(args.model, threads=args.threads, mode="per-point")
    name = engine.metadata.get("hsurf.model_name", "?")
    print(f"scene: {len(points):,} points ({what}); model {name} (P = {engine.patch_size}, "
          f"fast mode: {'yes' if engine.has_fast_mode else 'no'}); {args.threads} threads")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene_las, out_las, npy = tmp / "scene.las", tmp / "out.las", tmp / "scene.npy"
        hsurf.write(scene_las, points)
        np.save(npy, points)

        # The CLI end to end (read LAS, normals, write LAS with every dimension).
        for coverage in args.fast_coverage if engine.has_fast_mode else [0]:
            command = ["normals", str(scene_las), "-o", str(out_las),
                       "--threads", str(args.threads), "--quiet"]
            if coverage:
                command += ["--fast", "--fast-coverage", str(coverage)]
            if args.model:
                command += ["--model", args.model]
            seconds, peak, done = cli_run(command)
            if done.returncode != 0:
                raise SystemExit(f"the CLI failed: {done.stderr[-2000:]}")
            label = f"hsurf CLI --fast, coverage {coverage} (LAS)" if coverage else \
                "hsurf CLI per-point (LAS in/out)"
            rows.append((label, seconds, len(points) / seconds, peak))
            out_las.unlink()
        cli_rows = len(rows)
        if args.no_per_point:
            sample = None
        else:
            sample = np.random.default_rng(0).choice(len(points), min(args.sample, len(points)),
                                                     replace=False)
        if sample is not None:
            cloud = hsurf.Cloud(points, threads=args.threads)
            start = time.perf_counter()
            engine.estimate(cloud, indices=sample)
            rate = len(sample) / (time.perf_counter() - start)
            rows.append((f"hsurf per-point ({len(sample):,}-point sample)", len(points) / rate,
                         rate, None))

        for kind in ("hsurf-pca", "open3d"):
            done = subprocess.run([sys.executable, "-c", _CHILD, kind, str(npy),
                                   str(args.threads)], capture_output=True, text=True)
            if done.returncode != 0:
                reason = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "?"
                print(f"{kind}: not run ({reason})")
                continue
            result = json.loads(done.stdout.strip().splitlines()[-1])
            label = "hsurf PCA k=32 (native)" if kind == "hsurf-pca" else "Open3D PCA KNN 32"
            rows.append((label, result["seconds"], len(points) / result["seconds"],
                         result["peak"]))

    print(f"{'method':<42} {'seconds':>10} {'points/s':>10} {'peak RSS':>10}")
    for label, seconds, rate, peak in rows:
        mem = f"{peak / 2**30:.2f} GiB" if peak else "-"
        extrapolated = " (extrapolated)" if "sample" in label else ""
        print(f"{label:<42} {seconds:10.1f} {rate:10,.0f} {mem:>10}{extrapolated}")
    if sample is not None and engine.has_fast_mode:
        for label, seconds, _, _ in rows[:cli_rows]:
            print(f"{label} vs per-point (extrapolated): {rows[cli_rows][1] / seconds:.1f}x "
                  "faster")


if __name__ == "__main__":
    main()
