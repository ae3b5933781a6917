"""Training step speed with freed memory kept in the process against glibc's default.

``hsurf train`` calls ``hsurf.training.memory.retain_freed_memory`` (glibc's malloc keeps
freed blocks instead of unmapping them or trimming the heap). The setting holds for the whole
process, so each variant runs in its own child process: ``system`` (glibc's defaults) and
``retain``, alternating for ``--rounds`` rounds. Each child times the training step as the
runs take it (``bench/train_step.py``'s ``index-bf16``: bf16 autocast, point head, batch 32
of 700-point patches) and reports its median step and its resident memory at the end.
Printed: each child's rate, then the ratio of the two variants' median rates.

Run:  python3 bench/train_memory.py [--rounds 3 --steps 6 --warmup 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

VARIANTS = ("system", "retain")


def child(args: argparse.Namespace) -> None:
    """One variant's measurement; prints one JSON line."""
    from hsurf.training.memory import retain_freed_memory

    applied = retain_freed_memory() if args.child == "retain" else False
    import torch
    from train_step import make_batch, run_variant

    from hsurf.training.config import ModelConfig
    from hsurf.training.model import HSurfNet

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = HSurfNet(ModelConfig(patch_size=args.patch, point_head=1))
    x, gt = make_batch(args.batch, args.patch)
    result = run_variant(args.child, model, lambda m, inp: m(inp), x, gt, args.warmup,
                         args.steps, lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    with open("/proc/self/statm") as statm:
        rss_mib = int(statm.read().split()[1]) * 4096 / 2**20
    print(json.dumps({"variant": args.child, "applied": applied, "rate": result["rate"],
                      "rss_mib": rss_mib}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--patch", type=int, default=700)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--child", choices=VARIANTS, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    if not sys.platform.startswith("linux"):
        sys.exit("this benchmark measures glibc's malloc settings: Linux only")

    rates: dict[str, list[float]] = {v: [] for v in VARIANTS}
    common = [f"--{k}={getattr(args, k)}" for k in ("batch", "patch", "threads", "warmup",
                                                     "steps")]
    for rnd in range(args.rounds):
        for variant in VARIANTS:
            out = subprocess.run(
                [sys.executable, str(Path(__file__).resolve()), "--child", variant, *common],
                check=True, capture_output=True, text=True).stdout
            line = json.loads(out.strip().splitlines()[-1])
            if variant == "retain" and not line["applied"]:
                sys.exit("retain_freed_memory() did not apply here (not glibc?)")
            rates[variant].append(line["rate"])
            print(f"round {rnd + 1} {variant:>6}: {line['rate']:6.2f} patches/s, "
                  f"resident at the end {line['rss_mib']:,.0f} MiB", flush=True)
    med = {v: statistics.median(r) for v, r in rates.items()}
    print(f"median rates: system {med['system']:.2f}, retain {med['retain']:.2f} patches/s; "
          f"ratio retain / system: {med['retain'] / med['system']:.2f}x")


if __name__ == "__main__":
    main()
