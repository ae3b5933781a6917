"""Training throughput of HSurf-Net on CPU: this implementation vs naive neighbour grouping.

One training step = forward + hsurf_loss + backward + Adam, batch 32 of 700-point patches,
2 threads.  Variants, all starting from the same weights and fed the same batch:

* ``index``:   ``HSurfNet.forward`` (index gathers, linear layers split over shared inputs).
* ``expand``:  the same forward with neighbour features grouped through an expanded
  (B, N, N, C) tensor (``expand_gather``), the naive grouping used in much point-cloud code.
* ``literal``: the published computation written literally (tiled x_i, concatenated edge
  features, [C, G] tiled over neighbours) with the expanded grouping.
* ``index-bf16``: ``index`` under ``torch.autocast("cpu", dtype=torch.bfloat16)``, as the
  training runs: the local aggregation stages in float32 and their few-channel BatchNorms
  through ``hsurf.training.batch_norm`` (``model.FLOAT32_EDGES_ON_CPU``,
  ``model.FUSED_BATCH_NORM_MAX_CHANNELS``).
* ``bf16-all``: ``index-bf16`` with both of those off: every layer follows autocast and every
  BatchNorm is PyTorch's (the training step before they were added).

Agreement of bf16 with fp32 is printed at the random initial weights (where an untrained
network's output is chaotic, so train-mode differences look large) and, with
``--checkpoint``, for trained weights on real training patches in train mode (batch
statistics): normal angles, loss and the cosine between the two gradients.

The header says whether the CPU has bfloat16 instructions: without them PyTorch emulates bf16
and ``index-bf16`` is slower than ``index`` (``hsurf train`` then warns). Freed memory is
kept in the process as ``hsurf train`` keeps it, unless ``--no-retain-freed-memory``.

Run:  python3 bench/train_step.py [--steps 5 --warmup 3] [--point-head 1] [--skip-literal]
      [--checkpoint training_runs/p256/weights.pt --data ../shared/data]
"""

from __future__ import annotations

import argparse
import copy
import resource
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext

import torch
from torch import Tensor

import hsurf.training.model as model_module
from hsurf.training.config import ModelConfig
from hsurf.training.loss import hsurf_loss
from hsurf.training.memory import retain_freed_memory
from hsurf.training.model import HSurfNet, expand_gather, reference_forward
from hsurf.training.precision import cpu_has_native_bf16
from hsurf.training.train import seed_point_targets, training_loss

Forward = Callable[[HSurfNet, Tensor], tuple[Tensor, ...]]


class ExpandGroupingNet(HSurfNet):
    """HSurfNet whose neighbour gathers go through an expanded (B, M, N, C) tensor."""

    def group(self, x: Tensor, idx: Tensor) -> Tensor:
        return expand_gather(x, idx)


def make_batch(batch: int, size: int, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Patches (B, P, 3) like the network input (origin first, sorted, unit ball) and normals."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(batch, size, 3, generator=gen)
    pts[:, :, 2] *= 0.1
    pts[:, 0] = 0.0
    order = torch.argsort(pts.norm(dim=-1), dim=1)
    pts = torch.gather(pts, 1, order.unsqueeze(-1).expand(-1, -1, 3))
    pts = pts / pts.norm(dim=-1).amax(dim=1).view(-1, 1, 1)
    gt = torch.nn.functional.normalize(
        torch.tensor([0.0, 0.0, 1.0]) + 0.1 * torch.randn(batch, 3, generator=gen), dim=-1
    )
    return pts, gt


@contextmanager
def autocast_everywhere() -> Iterator[None]:
    """bf16 autocast with the float32 edge stages and the few-channel BatchNorm turned off."""
    saved = model_module.FLOAT32_EDGES_ON_CPU, model_module.FUSED_BATCH_NORM_MAX_CHANNELS
    model_module.FLOAT32_EDGES_ON_CPU, model_module.FUSED_BATCH_NORM_MAX_CHANNELS = False, 0
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            yield
    finally:
        model_module.FLOAT32_EDGES_ON_CPU, model_module.FUSED_BATCH_NORM_MAX_CHANNELS = saved


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_variant(
    name: str,
    model: HSurfNet,
    forward: Forward,
    x: Tensor,
    gt: Tensor,
    warmup: int,
    steps: int,
    autocast: Callable[[], AbstractContextManager[object]] = nullcontext,
) -> dict[str, float]:
    """Time ``warmup + steps`` training steps; returns rate and first-step outputs."""
    opt = torch.optim.Adam(model.parameters(), lr=5e-4)
    model.train()
    times: list[float] = []
    first_loss = float("nan")
    for step in range(warmup + steps):
        t0 = time.perf_counter()
        with autocast():
            outputs = forward(model, x)
            points = seed_point_targets(outputs, gt)
            total, _ = training_loss(outputs, x, gt, points)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        dt = time.perf_counter() - t0
        if step == 0:
            first_loss = float(total.detach())
        if step >= warmup:
            times.append(dt)
    med = statistics.median(times)
    rate = x.shape[0] / med
    print(
        f"{name:>11}: {rate:7.2f} patches/s  (median step {med:6.2f} s, "
        f"min {min(times):6.2f} s, max {max(times):6.2f} s; "
        f"max RSS so far {max_rss_mib():.0f} MiB)",
        flush=True,
    )
    return {"rate": rate, "first_loss": first_loss}


def angle_deg(a: Tensor, b: Tensor) -> Tensor:
    """Unoriented angle (degrees) between rows of a and b (B, 3), computed in float64."""
    a, b = a.double(), b.double()
    sin = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
    return torch.rad2deg(torch.atan2(sin, (a * b).sum(-1).abs()))


def trained_agreement(checkpoint: str, data: str | None, batches: int = 4) -> None:
    """fp32 vs bf16 (and bf16-all) training step on a trained checkpoint: outputs, loss and
    gradients."""
    import numpy as np

    from hsurf.training.dataset import DataConfig, TrainingStream
    from hsurf.training.train import model_from_checkpoint

    model, state = model_from_checkpoint(checkpoint)
    fields = dict(state["data_config"])
    if data:
        fields["data_dir"] = data
    stream = TrainingStream(DataConfig.from_dict(fields), model.cfg.patch_size,
                            np.random.default_rng(5))
    weights = copy.deepcopy(model.state_dict())

    contexts: dict[str, Callable[[], AbstractContextManager[object]]] = {
        "fp32": nullcontext,
        "bf16": lambda: torch.autocast("cpu", dtype=torch.bfloat16),
        "bf16-all": autocast_everywhere,
    }

    def step(variant: str, x: Tensor, n: Tensor) -> tuple[Tensor, float, Tensor]:
        net = copy.deepcopy(model)
        net.load_state_dict(weights)
        net.train()
        with contexts[variant]():
            out = net(x)
        loss, _ = hsurf_loss(out[0].float(), out[1].float(), x, n)
        loss.backward()
        grad = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
        return out[0].detach().float(), float(loss.detach()), grad

    print(f"trained agreement ({checkpoint}, patch {model.cfg.patch_size}, train mode, "
          f"{batches} real batches of 32):")
    for _ in range(batches):
        patches, normals = stream.next_batch(32)[:2]
        x, n = torch.from_numpy(patches), torch.from_numpy(normals)
        n32, l32, g32 = step("fp32", x, n)
        for variant in ("bf16", "bf16-all"):
            n16, l16, g16 = step(variant, x, n)
            ang = angle_deg(n16, n32)
            cos = float(torch.nn.functional.cosine_similarity(g32, g16, dim=0))
            print(f"  {variant:>8} vs fp32: normals max {ang.max():.3f} deg "
                  f"(mean {ang.mean():.3f}), loss {l16:.5f} vs {l32:.5f}, "
                  f"gradient cosine {cos:.4f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--patch", type=int, default=700)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--skip-literal", action="store_true", help="omit the slowest variant")
    parser.add_argument("--point-head", type=int, choices=[0, 1], default=0,
                        help="1: the model with the point head, as the training runs have")
    parser.add_argument("--checkpoint", default=None,
                        help="also compare bf16 with fp32 on this trained checkpoint")
    parser.add_argument("--data", default=None, help="data folder for --checkpoint's patches")
    parser.add_argument("--retain-freed-memory", action=argparse.BooleanOptionalAction,
                        default=True, help="glibc keeps freed memory, as `hsurf train` does "
                        "by default (bench/train_memory.py measures the difference)")
    args = parser.parse_args()
    if args.retain_freed_memory:
        retain_freed_memory()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.checkpoint:
        trained_agreement(args.checkpoint, args.data)
    cfg = ModelConfig(patch_size=args.patch, point_head=args.point_head)
    base = HSurfNet(cfg)
    state = copy.deepcopy(base.state_dict())
    x, gt = make_batch(args.batch, args.patch)
    native = {True: "yes", False: "no (emulated)", None: "unknown"}[cpu_has_native_bf16()]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, "
        f"patch {args.patch}, {args.warmup} warm-up + {args.steps} timed steps; "
        f"bfloat16 instructions on this CPU: {native}"
    )

    def fresh(cls: type[HSurfNet] = HSurfNet) -> HSurfNet:
        model = cls(cfg)
        model.load_state_dict(state)
        return model

    # Agreement at identical weights (train mode = batch statistics, one forward, no update).
    with torch.no_grad():
        outs = {
            "index": HSurfNet.forward(fresh(), x)[:2],
            "expand": HSurfNet.forward(fresh(ExpandGroupingNet), x)[:2],
            "literal": reference_forward(fresh(), x),
        }
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outs["index-bf16"] = HSurfNet.forward(fresh(), x)[:2]
        with autocast_everywhere():
            outs["bf16-all"] = HSurfNet.forward(fresh(), x)[:2]
    losses = {k: float(hsurf_loss(n.float(), w.float(), x, gt)[0]) for k, (n, w) in outs.items()}
    ref_n, ref_w = outs["index"]
    for k, (n, w) in outs.items():
        if k == "index":
            continue
        ang = angle_deg(n, ref_n)
        print(
            f"agreement {k:>10} vs index: normals max {ang.max():.2e} deg (mean {ang.mean():.2e}),"
            f" weights max |dw| {(w.float() - ref_w).abs().max():.2e},"
            f" loss {losses[k]:.6f} vs {losses['index']:.6f}"
        )

    # bf16 agreement in eval mode (running statistics instead of batch statistics).
    with torch.no_grad():
        ev = fresh().eval()
        n32, w32 = ev(x)[:2]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            n16, w16 = ev(x)[:2]
    ang = angle_deg(n16, n32)
    print(
        f"agreement index-bf16 vs index (eval mode): normals max {ang.max():.2e} deg "
        f"(mean {ang.mean():.2e}), weights max |dw| {(w16.float() - w32).abs().max():.2e}"
    )

    def plain(model: HSurfNet, inp: Tensor) -> tuple[Tensor, ...]:
        return model(inp)

    def literal(model: HSurfNet, inp: Tensor) -> tuple[Tensor, Tensor]:
        return reference_forward(model, inp, expand_gather)

    def bf16() -> AbstractContextManager[object]:
        return torch.autocast("cpu", dtype=torch.bfloat16)

    w, s = args.warmup, args.steps
    res = {"index": run_variant("index", fresh(), plain, x, gt, w, s)}
    res["index-bf16"] = run_variant("index-bf16", fresh(), plain, x, gt, w, s, bf16)
    res["bf16-all"] = run_variant("bf16-all", fresh(), plain, x, gt, w, s, autocast_everywhere)
    print(f"ratio index-bf16 / bf16-all: "
          f"{res['index-bf16']['rate'] / res['bf16-all']['rate']:.2f}x")
    res["expand"] = run_variant("expand", fresh(ExpandGroupingNet), plain, x, gt, w, s)
    if not args.skip_literal:
        res["literal"] = run_variant("literal", fresh(), literal, x, gt, w, s)

    base_rate = res["index"]["rate"]
    for k, r in res.items():
        if k != "index":
            print(f"ratio index / {k}: {base_rate / r['rate']:.2f}x")
    print("first-step loss: " + ", ".join(f"{k} {r['first_loss']:.6f}" for k, r in res.items()))


if __name__ == "__main__":
    main()
