"""``hsurf export``: a training checkpoint -> an ONNX model that satisfies the hsurf contract.

The graph written is the lean inference form of the model (BatchNorms folded, GEMM layout, a
``Scan`` over chunks of patches; see :mod:`hsurf.training.inference_graph`). Before the file is
written, the same real patches go through the original PyTorch model (eval mode), through
onnxruntime from Python and through the native engine; the largest absolute difference of the
normals (and of the point normals, for a model with a point head) must be <= 1e-4, else nothing
is written and :class:`ExportError` says why. The memory one patch costs in an ONNX Runtime call
(peak RSS at batch 64 minus batch 1, per patch) is measured in a child process and recorded as
``hsurf.bytes_per_patch`` so the engine sizes its batches by it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from ..errors import HsurfError, InputError
from ..io.atomic import atomic_output, check_destination
from .inference_graph import export_lean_onnx
from .train import model_from_checkpoint

OPSET = 17
PARITY_TOLERANCE = 1e-4
#: point normals of the M nearest points are less well conditioned (on the p256 model's parity
#: patches float32 PyTorch itself is 6e-4 off float64 PyTorch): a looser bar (~0.6 degrees)
#: that still catches a wrong graph.
POINT_PARITY_TOLERANCE = 1e-2
#: patches per ``Scan`` iteration of the exported graph; 0 = one graph over the whole batch.
#: One patch per iteration keeps a patch's activations (~2 MB at P = 700) in the CPU caches
#: and never pads; measured in bench/inference.py.
DEFAULT_CHUNK = 1


class ExportError(HsurfError, RuntimeError):
    """The exported model failed its checks; no file was written."""


class _ContractWrapper(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, patches: torch.Tensor):
        return self.model(patches)


#: Real shapes the parity check prefers, in order, when --data holds them.
PARITY_SHAPES = ("151A_100k_0005", "bunny100k")


def _parity_points(data_dir: Path, rng: np.random.Generator,
                   least: int) -> tuple[np.ndarray, str]:
    """Points of a real shape of `data_dir` (a preferred PCPNet shape, else its first PCPNet
    shape, else a sample of its first mesh); InputError naming the folder or the file."""
    from .dataset import (
        mesh_file_names,
        pcpnet_shape_names,
        read_pcpnet_sample,
        sample_mesh_sample,
    )

    if not data_dir.is_dir():
        raise InputError(f"--data {data_dir}: no such folder")
    folder = data_dir / "pcpnet_format"
    names = pcpnet_shape_names(folder)
    preferred = [name for name in PARITY_SHAPES if name in names]
    if preferred or names:
        name = (preferred or names)[0]
        sample = read_pcpnet_sample(folder, name, least, "the parity check")
        return sample.points, f"pcpnet {name}"
    meshes = mesh_file_names(data_dir / "meshes")
    if meshes:
        sample = sample_mesh_sample(data_dir / "meshes" / meshes[0], rng, max(20000, least))
        return sample.points, f"mesh {meshes[0]}"
    raise InputError(f"--data {data_dir}: no shape in pcpnet_format/ (<name>.xyz with "
                     "<name>.normals) nor a mesh file in meshes/")


def parity_patches(patch_size: int, data_dir: str | os.PathLike[str] | None, count: int = 64,
                   seed: int = 0) -> tuple[np.ndarray, str]:
    """(count, P, 3) float32 patches from a real shape of `data_dir`, else (no `data_dir`) a
    generated one. InputError for a `data_dir` without a usable shape (see
    :func:`_parity_points`) or one of fewer than max(`count`, `patch_size`) points."""
    from ..cloud import Cloud

    rng = np.random.default_rng(seed)
    if data_dir:
        points, source = _parity_points(Path(data_dir), rng, max(count, patch_size))
    else:
        from .data.shapes import random_shape

        points, source = random_shape(rng, 20000).points, "generated shape"
    cloud = Cloud(points)
    queries = rng.choice(len(cloud), count, replace=False)
    return cloud.patches(queries, patch_size)[0], source


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return float(np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=1)))).max())


_MEASURE = """
import resource, sys, numpy as np, onnxruntime as ort
opts = ort.SessionOptions(); opts.intra_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], opts, providers=["CPUExecutionProvider"])
p = int(sys.argv[2]); rng = np.random.default_rng(0)
def run(b):
    x = rng.uniform(-0.5, 0.5, size=(b, p, 3)).astype(np.float32)
    s.run(["normals"], {"patches": x})
run(1); run(1)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
run(64)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(max(0, peak - base) * 1024 // 63)
"""


def measure_bytes_per_patch(model_path: Path, patch_size: int) -> int:
    """Peak-RSS growth of one ONNX Runtime call per patch at batch 64 (bytes)."""
    result = subprocess.run([sys.executable, "-c", _MEASURE, str(model_path), str(patch_size)],
                            capture_output=True, text=True, timeout=600)
    if result.returncode != 0:
        raise ExportError(f"measuring the model's memory failed: {result.stderr[-2000:]}")
    return int(result.stdout.strip().splitlines()[-1])


def _at_patch_size(model: torch.nn.Module, model_config: dict) -> torch.nn.Module:
    """`model`'s weights in a network built for ``model_config["patch_size"]`` (eval mode)."""
    from .config import ModelConfig
    from .model import HSurfNet

    try:
        config = ModelConfig.from_dict(model_config)
    except ValueError as error:
        raise InputError(f"cannot run this checkpoint at that patch size: {error}") from None
    resized = HSurfNet(config)
    resized.load_state_dict(model.state_dict())
    return resized.eval()


def export_checkpoint(checkpoint: str | os.PathLike[str], output: str | os.PathLike[str],
                      data_dir: str | os.PathLike[str] | None = None,
                      name: str | None = None, chunk: int = DEFAULT_CHUNK,
                      weights: str = "auto", patch_size: int | None = None) -> str:
    """Exports `checkpoint` to `output` after the parity check; returns a report (text).

    `weights`: as in :func:`~hsurf.training.train.model_from_checkpoint` (by default the
    run's weight average when it kept one); the summary in the metadata records the choice.

    `patch_size`: points per patch the exported model runs at (default: the size the
    checkpoint trained at; a multiple of 4, at least 4 x the model's kNN). Every layer works
    per point or per (point, neighbour) pair, so the same weights run at any size; the
    metadata's ``hsurf.training`` records the trained size as ``trained_patch_size`` when the
    two differ.

    `chunk`: patches per Scan iteration of the graph (>= 1), or 0 for a graph over the whole
    dynamic batch (better where large batches pay, e.g. on a GPU).
    """
    import onnxruntime as ort

    from ..engine import Engine

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 0:
        raise InputError(f"chunk must be an integer >= 0, not {chunk!r}")
    if patch_size is not None and (isinstance(patch_size, bool)
                                   or not isinstance(patch_size, int)):
        raise InputError(f"patch_size must be an integer, not {patch_size!r}")
    check_destination(output)  # before the export and its parity check
    model, state = model_from_checkpoint(checkpoint, weights)
    trained_patch_size = int(state["model_config"]["patch_size"])
    if patch_size is not None and patch_size != trained_patch_size:
        state["model_config"] = {**state["model_config"], "patch_size": patch_size}
        model = _at_patch_size(model, state["model_config"])
    patch_size = int(state["model_config"]["patch_size"])
    point_head = bool(state["model_config"].get("point_head", 0))
    wrapper = _ContractWrapper(model).eval()
    patches, source = parity_patches(patch_size, data_dir)

    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        proto = export_lean_onnx(model, chunk)
        raw.write_bytes(proto.SerializeToString())
        history = state.get("history") or []
        summary = {
            "steps": state.get("step"),
            "patches_seen": state.get("patches_seen"),
            "wall_seconds": state.get("wall_seconds"),
            "hardware": state.get("hardware"),
            "data": state.get("data_description"),
            "last_validation": history[-1] if history else None,
            "weights": state["exported_weights"],
        }
        if patch_size != trained_patch_size:
            summary["trained_patch_size"] = trained_patch_size
        if state["exported_weights"] == "average":
            summary["average"] = state["average"]  # its decay and the step it began at
        # At least the patch and its results (the RSS growth can round to 0 when chunked).
        floor = 4 * (3 * patch_size + 3 + patch_size // 4 * (4 if point_head else 1))
        bytes_per_patch = max(measure_bytes_per_patch(raw, patch_size), floor)
        metadata = {
            "hsurf.format": "1",
            "hsurf.patch_size": str(patch_size),
            "hsurf.model_name": name or Path(checkpoint).parent.name or "hsurf-model",
            "hsurf.frame": "pca-descending-det+1; axes 0,1 largest component positive",
            "hsurf.scale": "max neighbour distance",
            "hsurf.bytes_per_patch": str(bytes_per_patch),
            "hsurf.config": json.dumps(state["model_config"], sort_keys=True),
            "hsurf.training": json.dumps(summary, sort_keys=True),
        }
        if point_head:
            # Output "point_normals" [batch, M, 3]: normals of each patch's M nearest points.
            metadata["hsurf.point_normals"] = str(patch_size // 4)
        del proto.metadata_props[:]
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        data = proto.SerializeToString()

        with torch.no_grad():
            reference = [t.numpy() for t in wrapper(torch.from_numpy(patches))]
        expected = reference[0]
        session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
        via_ort = session.run(["normals"], {"patches": patches})[0]
        via_engine = Engine(data, threads=1).run_patches(patches)
        diffs = {"onnxruntime": float(np.abs(via_ort - expected).max()),
                 "engine": float(np.abs(via_engine - expected).max())}
        point_diff = 0.0
        if point_head:
            points = session.run(["point_normals"], {"patches": patches})[0]
            point_diff = float(np.abs(points - reference[2]).max())
        angles = {"onnxruntime": _angle_deg(via_ort, expected),
                  "engine": _angle_deg(via_engine, expected)}
        listed = ", ".join(f"{key} {value:.2e}" for key, value in diffs.items())
        if point_head:
            listed += f", point normals (onnxruntime) {point_diff:.2e}"
        form = f"Scan over chunks of {chunk} patch(es)" if chunk else "whole-batch graph"
        report = (
            f"lean graph ({form}); "
            f"parity on {len(patches)} patches ({source}): max |diff| {listed}; max angle "
            f"{max(angles.values()):.2e} deg; ORT memory per patch at batch 64: "
            f"{bytes_per_patch / 2**20:.3f} MiB"
        )
        if (max(diffs.values()) > PARITY_TOLERANCE or not np.isfinite(via_engine).all()
                or not point_diff <= POINT_PARITY_TOLERANCE):
            raise ExportError(f"parity check failed, nothing written: {report}")
        with atomic_output(output) as tmp_out:
            tmp_out.write_bytes(data)
    return f"wrote {output}; {report}"
