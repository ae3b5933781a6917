"""The lean inference graph: same outputs as HSurfNet.eval(), and its ONNX export runs."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
torch.set_num_threads(1)  # small models; extra threads only contend on a shared machine

import hsurf  # noqa: E402
from hsurf.training.config import ModelConfig  # noqa: E402
from hsurf.training.inference_graph import (  # noqa: E402
    export_lean_onnx,
    lean_module,
    output_names,
)
from hsurf.training.model import HSurfNet  # noqa: E402

CONFIGS = {
    "small": ModelConfig(patch_size=64),
    "small-points": ModelConfig(patch_size=64, point_head=1),
    "other-shape-points": ModelConfig(patch_size=96, knn=8, rpe_knn=12, la_stages=2,
                                      la_layers=4, fit_blocks=2, point_head=1),
    "wide-rpe": ModelConfig(patch_size=64, la_layers=2, rpe_knn=20, fit_blocks=1,
                            code_channels=(64,)),
}


def make_patches(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    """Network-style patches (B, P, 3): query first at the origin, sorted, unit ball."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(batch, size, 3, generator=gen)
    pts[:, :, 2] *= 0.2
    pts[:, 0] = 0.0
    order = torch.argsort(pts.norm(dim=-1), dim=1)
    pts = torch.gather(pts, 1, order.unsqueeze(-1).expand(-1, -1, 3))
    return pts / pts.norm(dim=-1).amax(dim=1).view(-1, 1, 1)


def trained_like(cfg: ModelConfig, seed: int = 0, negative_scales: bool = False) -> HSurfNet:
    """HSurfNet in eval mode with non-trivial BatchNorm statistics and affine parameters."""
    torch.manual_seed(seed)
    model = HSurfNet(cfg)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                c = mod.num_features
                mod.running_mean.copy_(0.2 * torch.randn(c, generator=gen))
                mod.running_var.copy_(0.5 + torch.rand(c, generator=gen))
                mod.weight.copy_(0.5 + torch.rand(c, generator=gen))
                if negative_scales:
                    mod.weight[::3] *= -1.0
                mod.bias.copy_(0.1 * torch.randn(c, generator=gen))
    return model.eval()


def max_diffs(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...]) -> list[float]:
    assert len(a) == len(b)
    return [float((x - y).abs().max()) for x, y in zip(a, b, strict=True)]


@pytest.mark.parametrize("negative_scales", [False, True], ids=["offset-stream", "explicit-bn"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_lean_module_matches_eval_model(name: str, negative_scales: bool) -> None:
    cfg = CONFIGS[name]
    model = trained_like(cfg, negative_scales=negative_scales)
    lean = lean_module(model)
    # Positive BatchNorm scales let the residual stream carry the pre-activation offsets.
    assert lean.fitting.offset_stream is not negative_scales
    x = make_patches(3, cfg.patch_size)
    with torch.no_grad():
        expected, got = model(x), lean(x)
    assert len(got) == (3 if cfg.point_head else 2)
    assert [t.shape for t in got] == [t.shape for t in expected]
    diffs = max_diffs(expected, got)
    assert diffs[0] <= 1e-5 and diffs[1] <= 1e-5, diffs
    if cfg.point_head:
        assert diffs[2] <= 1e-4, diffs


def test_lean_module_batch_of_one_and_copies_weights() -> None:
    cfg = CONFIGS["small"]
    model = trained_like(cfg)
    lean = lean_module(model)
    x = make_patches(1, cfg.patch_size, seed=3)
    with torch.no_grad():
        before = lean(x)[0]
        assert max_diffs(model(x), lean(x))[0] <= 1e-5
        for p in model.parameters():
            p.add_(1.0)  # the lean module holds folded copies, not views
        assert torch.equal(lean(x)[0], before)
    assert not any(t.requires_grad for t in lean.buffers())


def test_lean_module_rejects_a_wrong_shape() -> None:
    lean = lean_module(trained_like(CONFIGS["small"]))
    with pytest.raises(ValueError, match="patches must have shape"):
        lean(torch.zeros(2, 60, 3))


def with_metadata(proto, cfg: ModelConfig) -> bytes:
    meta = {"hsurf.format": "1", "hsurf.patch_size": str(cfg.patch_size)}
    if cfg.point_head:
        meta["hsurf.point_normals"] = str(cfg.num_out)
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    return proto.SerializeToString()


@pytest.mark.parametrize("chunk", [0, 1, 2], ids=["whole-batch", "chunk1", "chunk2"])
@pytest.mark.parametrize("name", ["small", "other-shape-points"])
def test_export_runs_in_onnxruntime_and_engine(name: str, chunk: int) -> None:
    import onnxruntime as ort

    cfg = CONFIGS[name]
    model = trained_like(cfg, seed=4)
    proto = export_lean_onnx(model, chunk)
    ops = {node.op_type for node in proto.graph.node}
    for node in proto.graph.node:
        for attr in node.attribute:
            if attr.type == attr.GRAPH:
                ops |= {n.op_type for n in attr.g.node}
    assert not ops & {"BatchNormalization", "GatherElements", "Where"}, ops
    data = with_metadata(proto, cfg)
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    engine = hsurf.Engine(data, threads=1)
    names = output_names(cfg)
    for batch in (1, 3):  # 3 is not a multiple of chunk 2: padded inside the graph
        x = make_patches(batch, cfg.patch_size, seed=batch)
        with torch.no_grad():
            expected = [t.numpy() for t in model(x)]
        got = session.run(names, {"patches": x.numpy()})
        assert [g.shape for g in got] == [e.shape for e in expected]
        for g, e in zip(got, expected, strict=True):
            assert np.abs(g - e).max() <= 1e-4
        via_engine = engine.run_patches(x.numpy())
        assert np.abs(via_engine - expected[0]).max() <= 1e-4


def test_export_rejects_a_negative_chunk() -> None:
    with pytest.raises(ValueError, match="chunk"):
        export_lean_onnx(trained_like(CONFIGS["small"]), -1)
