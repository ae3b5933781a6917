"""Per-point inference speed: ONNX graph variants through the native engine vs naive PyTorch.

On real patches (../shared/data/pcpnet_format/bunny100k, else a generated shape), in one
process and interleaved (every repeat runs every variant once; the best repeat counts, as the
machine may be shared):

- fp32 plain: ``torch.onnx.export`` of ``HSurfNet`` as it is (the former export);
- fp32 lean: ``lean_module`` (BatchNorms folded, GEMM layout) over the whole batch, at several
  batch sizes, and wrapped in a Scan over chunks of 1 and 2 patches (chunk 1 is what
  ``hsurf export`` writes);
- int8: the lean graph after ``onnxruntime.quantization.quantize_static`` (QDQ, per-channel
  weights, MatMul/Gemm only, calibrated on patches of another shape);
- PyTorch: ``HSurfNet.eval()`` (the naive baseline, batch 16) and the lean module, fp32 and
  bf16 autocast (ONNX Runtime's CPU provider has no bf16 MatMul, so bf16 is a reference only).

Each row: patches/s (best repeat), CPU ms per patch (process CPU time, all threads: less
sensitive to other load), the speed ratio to naive PyTorch, and the max / mean angle between
its normals and fp32 PyTorch's on the same patches. ``Engine.estimate`` rows time the whole
per-point path (patch extraction included) on the real cloud.

    python bench/inference.py                      # P = 700, random weights (seed 0)
    python bench/inference.py --patch-size 256 --checkpoint training_runs/p256/weights.pt
    python bench/inference.py --profile            # also ONNX Runtime's top operators
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

import hsurf
from hsurf.training.config import ModelConfig
from hsurf.training.export import _ContractWrapper, measure_bytes_per_patch
from hsurf.training.inference_graph import (
    chunked_graph,
    export_lean_onnx,
    lean_module,
    output_names,
)
from hsurf.training.model import HSurfNet

from _data import SHARED_DATA

TORCH_BATCH = 16


# ---------------------------------------------------------------------------- inputs
def load_model(patch_size: int, checkpoint: str | None, seed: int) -> tuple[HSurfNet, str]:
    """fp32 eval model: from `checkpoint`, or random init with `seed`."""
    if checkpoint:
        from hsurf.training.train import model_from_checkpoint

        model, _ = model_from_checkpoint(checkpoint)
        if model.cfg.patch_size != patch_size:
            raise SystemExit(f"{checkpoint} has patch size {model.cfg.patch_size}, "
                             f"not {patch_size} (pass --patch-size)")
        return model, f"checkpoint {checkpoint}"
    torch.manual_seed(seed)
    return HSurfNet(ModelConfig(patch_size=patch_size)).eval(), f"random init (seed {seed})"


def real_cloud(name: str, seed: int) -> tuple[np.ndarray, str]:
    """(N, 3) points of a PCPNet shape from ../shared/data, else a generated shape."""
    folder = SHARED_DATA / "pcpnet_format"
    if (folder / f"{name}.xyz").is_file():
        from hsurf.training.data.pcpnet import read_shape

        return read_shape(folder, name).points, f"pcpnet {name}"
    from hsurf.training.data.shapes import random_shape

    return random_shape(np.random.default_rng(seed), 100_000).points, "generated shape"


def patches_of(points: np.ndarray, count: int, patch_size: int, seed: int) -> np.ndarray:
    queries = np.random.default_rng(seed).choice(len(points), count, replace=False)
    return hsurf.extract_patches(points, queries, patch_size)[0]


# ---------------------------------------------------------------------------- variants
def with_metadata(proto, model: HSurfNet, bytes_per_patch: int | None = None) -> bytes:
    """Serialised model with the hsurf contract metadata."""
    cfg = model.cfg
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(cfg.patch_size)}
    if bytes_per_patch is not None:
        meta["hsurf.bytes_per_patch"] = str(bytes_per_patch)
    if cfg.point_head:
        meta["hsurf.point_normals"] = str(cfg.num_out)
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    return proto.SerializeToString()


def plain_onnx(model: HSurfNet):
    """The former export: HSurfNet traced as it is, dynamic batch."""
    import onnx

    names = output_names(model.cfg)
    buffer = io.BytesIO()
    example = torch.rand(2, model.cfg.patch_size, 3) - 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_ContractWrapper(model).eval(), (example,), buffer,
                          input_names=["patches"], output_names=names,
                          dynamic_axes={n: {0: "batch"} for n in ["patches", *names]},
                          opset_version=17, dynamo=False)
    return onnx.load_from_string(buffer.getvalue())


def int8_onnx(model: HSurfNet, calibration: np.ndarray, tmp: Path):
    """Lean graph (static batch 1) -> quantize_static QDQ per-channel -> Scan over patches."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.items = iter([{"patches": calibration[i : i + 1]}
                               for i in range(len(calibration))])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.items, None)

    onnx.save(export_lean_onnx(model, 1, wrap=False), tmp / "lean1.onnx")
    quant_pre_process(str(tmp / "lean1.onnx"), str(tmp / "pre.onnx"), skip_symbolic_shape=True)
    # The kNN distance product stays float: int8 distances would change the neighbour sets.
    knn = [n.name for n in onnx.load(str(tmp / "pre.onnx")).graph.node
           if n.op_type == "MatMul" and n.name.count("/") == 1]
    quantize_static(str(tmp / "pre.onnx"), str(tmp / "int8.onnx"), Reader(),
                    quant_format=QuantFormat.QDQ, op_types_to_quantize=["MatMul", "Gemm"],
                    nodes_to_exclude=knn,
                    per_channel=True, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax)
    return chunked_graph(onnx.load(str(tmp / "int8.onnx")), 1)


# ---------------------------------------------------------------------------- measuring
def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unoriented angle (degrees) between rows of a and b, (B, 3) each."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=1))))


def in_batches(fn: Callable[[np.ndarray], np.ndarray], patches: np.ndarray,
               batch: int) -> np.ndarray:
    return np.concatenate([fn(patches[i : i + batch]) for i in range(0, len(patches), batch)])


def torch_runner(module: torch.nn.Module, bf16: bool) -> Callable[[np.ndarray], np.ndarray]:
    def run(x: np.ndarray) -> np.ndarray:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return module(torch.from_numpy(x))[0].float().numpy()

    return run


def ort_profile(data: bytes, patches: np.ndarray, threads: int, batch: int, top: int) -> str:
    """Top operator types by kernel time (a Scan's own time, which contains its body's, is left
    out), sessions set up as the engine's."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = os.path.join(tmp, "ort")
        session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        for _ in range(3):
            session.run(["normals"], {"patches": patches[:batch]})
        events = json.loads(Path(session.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    nodes: dict[str, set[str]] = collections.defaultdict(set)
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            op = event["args"]["op_name"]
            if op not in ("Scan", "Loop", "If"):
                per_op[op] += event["dur"]
                nodes[op].add(event["name"])
    total = sum(per_op.values())
    return "\n".join(f"    {op:24s} {100 * t / total:5.1f} %  ({len(nodes[op])} nodes)"
                     for op, t in per_op.most_common(top))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patch-size", type=int, default=700)
    parser.add_argument("--checkpoint", default=None,
                        help="training checkpoint (default: random init, --seed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--patches", type=int, default=48, help="real patches timed")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--torch-patches", type=int, default=16,
                        help="patches timed for the PyTorch rows (slow)")
    parser.add_argument("--estimate-queries", type=int, default=64)
    parser.add_argument("--no-int8", action="store_true")
    parser.add_argument("--profile", action="store_true", help="print ORT's top operators")
    args = parser.parse_args()
    p, threads = args.patch_size, args.threads
    torch.set_num_threads(threads)

    model, origin = load_model(p, args.checkpoint, args.seed)
    points, cloud_name = real_cloud("bunny100k", args.seed)
    patches = patches_of(points, args.patches, p, args.seed)
    torch_patches = patches[: max(TORCH_BATCH, args.torch_patches)]
    calib_points, calib_name = real_cloud("151A_100k_0005", args.seed + 1)
    calibration = patches_of(calib_points, 32, p, args.seed + 1)
    print(f"P = {p}, {origin}, point_head = {model.cfg.point_head}; {len(patches)} real "
          f"patches of {cloud_name}; {threads} threads; best of {args.repeats} interleaved "
          f"repeats (CPU time: process, all threads); int8 calibrated on {len(calibration)} "
          f"patches of {calib_name}; ONNX Runtime {hsurf.runtime_info()['version']}, torch "
          f"{torch.__version__}")

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        plain = plain_onnx(model)
        (tmp / "plain.onnx").write_bytes(plain.SerializeToString())
        graphs: dict[str, bytes] = {
            "fp32 plain": with_metadata(plain, model,
                                        measure_bytes_per_patch(tmp / "plain.onnx", p)),
            "fp32 lean": with_metadata(export_lean_onnx(model, 0), model),
        }
        for chunk in (1, 2):
            proto = export_lean_onnx(model, chunk)
            (tmp / "lean.onnx").write_bytes(proto.SerializeToString())
            bpp = max(measure_bytes_per_patch(tmp / "lean.onnx", p), 12 * p)
            graphs[f"fp32 lean, scan chunk {chunk}"] = with_metadata(proto, model, bpp)
        if not args.no_int8:
            proto = int8_onnx(model, calibration, tmp)
            graphs["int8 lean, scan chunk 1"] = with_metadata(proto, model, 12 * p)

    engines = {name: hsurf.Engine(data, threads=threads, mode="per-point")
               for name, data in graphs.items()}
    runners: dict[str, Callable[[np.ndarray], np.ndarray]] = {
        name: engine.run_patches for name, engine in engines.items()}
    single = "fp32 lean, scan chunk 1, 1 thread"
    runners[single] = hsurf.Engine(graphs["fp32 lean, scan chunk 1"], threads=1).run_patches
    lean = lean_module(model)
    runners.update({
        "torch fp32 naive (HSurfNet)": torch_runner(model, False),
        "torch bf16 autocast (HSurfNet)": torch_runner(model, True),
        "torch fp32 lean module": torch_runner(lean, False),
        "torch bf16 autocast lean module": torch_runner(lean, True),
    })
    # (variant, batch) rows; torch rows run on fewer patches (slow).
    plan = [("fp32 plain", b) for b in (1, 16)]
    plan += [("fp32 lean", b) for b in (1, 8, 16, 32, 48)]
    plan += [(name, 48) for name in runners if "scan" in name]
    plan += [(name, TORCH_BATCH) for name in runners if name.startswith("torch")]

    reference = in_batches(torch_runner(model, False), patches, TORCH_BATCH)
    accuracy: dict[str, tuple[float, float]] = {}
    best: dict[tuple[str, int], tuple[float, float]] = {}
    for _ in range(args.repeats):
        for name, batch in plan:
            data = torch_patches if name.startswith("torch") else patches
            run = runners[name]
            run(data[:batch])  # warm-up (first-call allocations)
            cpu, wall = time.process_time(), time.perf_counter()
            got = in_batches(run, data, batch)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            old = best.get((name, batch), (0.0, np.inf))
            best[(name, batch)] = (max(old[0], len(data) / wall),
                                   min(old[1], 1e3 * cpu / len(data)))
            if name not in accuracy:
                angle = angles_deg(got, reference[: len(got)])
                accuracy[name] = (float(angle.max()), float(angle.mean()))

    naive = best[("torch fp32 naive (HSurfNet)", TORCH_BATCH)][0]
    print(f"\n{'variant':36s} {'batch':>5s} {'patches/s':>9s} {'CPU ms/p':>8s} "
          f"{'x naive':>7s} {'max deg':>9s} {'mean deg':>9s}")
    for (name, batch), (rate, cpu_ms) in best.items():
        worst, mean = accuracy[name]
        print(f"{name:36s} {batch:5d} {rate:9.1f} {cpu_ms:8.1f} {rate / naive:7.2f} "
              f"{worst:9.2e} {mean:9.2e}")
    print("bf16 through ONNX Runtime: n/a (its CPU provider has no bf16 MatMul kernel)")

    # Whole per-point path on the real cloud (patch extraction + network), engine batching.
    cloud = hsurf.Cloud(points, threads=threads)
    queries = np.random.default_rng(args.seed + 2).choice(len(points), args.estimate_queries,
                                                          replace=False)
    estimate_rows = [n for n in ("fp32 plain", "fp32 lean, scan chunk 1",
                                 "int8 lean, scan chunk 1") if n in engines]
    rates = dict.fromkeys(estimate_rows, 0.0)
    normals = {}
    for _ in range(args.repeats):
        for name in estimate_rows:
            start = time.perf_counter()
            normals[name] = engines[name].estimate(cloud, indices=queries)
            rates[name] = max(rates[name], len(queries) / (time.perf_counter() - start))
    print(f"\nEngine.estimate, {len(queries)} queries of {cloud_name} (patch extraction "
          "included; engine-chosen batch):")
    for name in estimate_rows:
        angle = angles_deg(normals[name], normals["fp32 plain"])
        print(f"  {name:32s} batch {engines[name].batch_size:5d}  {rates[name]:7.1f} patches/s"
              f"  ({rates[name] / naive:5.2f} x naive torch)  max deg vs plain "
              f"{angle.max():.2e}")

    if args.profile:
        for name in ("fp32 plain", "fp32 lean, scan chunk 1"):
            print(f"\nONNX Runtime profile, {name}, batch 16, {threads} threads:")
            print(ort_profile(graphs[name], patches, threads, 16, 12))


if __name__ == "__main__":
    main()
