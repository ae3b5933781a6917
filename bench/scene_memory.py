"""Peak memory of `process_las` against its budget, at growing point counts.

Generated LAS scenes (rolling ground with flat roofs, ~1 point per m^2, UTM offsets, 1 mm
scale) of each `--points` count, run with the tiny constant-normal contract model so that the
figure is hsurf's own working memory, not a network's. Each size runs in two fresh
subprocesses: one that only imports and builds the Engine (the baseline: interpreter,
libraries, model) and one that also runs `process_las`. Prints peak RSS (VmHWM, Linux), the
working memory above the baseline and its ratio to the budget.

    python bench/scene_memory.py [--points 250000 1000000 4000000] [--budget 64]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import laspy
import numpy as np

_CHILD = textwrap.dedent("""
    import json, sys, time
    import hsurf
    from hsurf.scene import process_las
    from hsurf.testing import constant_normal_model

    def peak_mib():
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmHWM")) / 1024

    src, dst, budget, run = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4] == "run"
    engine = hsurf.Engine(constant_normal_model(32), threads=2, memory_budget_mb=budget / 4)
    start = time.perf_counter()
    if run:
        process_las(src, dst, engine, memory_budget_mb=budget)
    print(json.dumps({"peak": peak_mib(), "seconds": time.perf_counter() - start}))
""")


def write_scene(path: Path, n: int) -> None:
    """n points of rolling ground with flat roofs as a LAS 1.2 file (point format 3)."""
    gen = np.random.default_rng(0)
    side = np.sqrt(n)
    x, y = gen.uniform(0, side, n), gen.uniform(0, side, n)
    z = 5 * np.sin(x / 37.0) * np.cos(y / 53.0) + 0.02 * gen.normal(size=n)
    z[(np.floor(x / 40) + np.floor(y / 40)) % 5 == 0] += 8.0
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = [500_000.0, 4_000_000.0, 0.0], [0.001, 0.001, 0.001]
    las = laspy.LasData(header)
    las.x, las.y, las.z = x + 500_000.0, y + 4_000_000.0, z
    las.gps_time = np.arange(n, dtype=np.float64)
    las.write(path)


def measure(src: Path, dst: Path, budget: float, run: bool) -> dict[str, float]:
    done = subprocess.run([sys.executable, "-c", _CHILD, str(src), str(dst), str(budget),
                           "run" if run else "base"], check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[250_000, 1_000_000, 4_000_000])
    parser.add_argument("--budget", type=float, default=64.0, help="memory budget, MiB")
    args = parser.parse_args()
    if not Path("/proc/self/status").exists():
        sys.exit("bench/scene_memory.py reads peak RSS from /proc (Linux only)")
    print(f"budget {args.budget:.0f} MiB; peak RSS in MiB")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.points:
            src, dst = Path(tmp) / f"scene{n}.las", Path(tmp) / "out.las"
            write_scene(src, n)
            base = measure(src, dst, args.budget, run=False)
            run = measure(src, dst, args.budget, run=True)
            working = run["peak"] - base["peak"]
            print(f"{n:>10,} points: peak {run['peak']:6.0f} (baseline {base['peak']:4.0f}), "
                  f"working {working:5.0f} = {working / args.budget:.2f}x the budget, "
                  f"{run['seconds']:.1f} s")


if __name__ == "__main__":
    main()
