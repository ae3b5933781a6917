"""Tests of the PyTorch HSurf-Net model, its configuration and its loss."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # small models; extra threads only contend on a shared machine

from hsurf.training.config import ModelConfig  # noqa: E402
from hsurf.training.loss import hsurf_loss  # noqa: E402
from hsurf.training.model import (  # noqa: E402
    HSurfNet,
    gather_neighbours,
    knn_indices,
    reference_forward,
)

SMALL = ModelConfig(patch_size=64)
PUBLISHED_PARAMETERS = 2_155_712


def make_patches(batch: int, size: int, seed: int = 0, dtype=None) -> torch.Tensor:
    """Network-style patches (B, P, 3): query at the origin first, sorted, in the unit ball."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(batch, size, 3, generator=gen)
    pts[:, :, 2] *= 0.1  # roughly a noisy plane
    pts[:, 0] = 0.0
    order = torch.argsort(pts.norm(dim=-1), dim=1)
    pts = torch.gather(pts, 1, order.unsqueeze(-1).expand(-1, -1, 3))
    pts = pts / pts.norm(dim=-1).amax(dim=1).view(-1, 1, 1)
    return pts if dtype is None else pts.to(dtype)


def n_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


# ---------------------------------------------------------------------------- model
def test_published_parameter_count() -> None:
    assert n_params(HSurfNet(ModelConfig())) == PUBLISHED_PARAMETERS
    assert n_params(HSurfNet()) == PUBLISHED_PARAMETERS


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("training", [False, True])
def test_output_shapes_and_ranges(batch: int, training: bool) -> None:
    if training and batch == 1:
        pytest.skip("BatchNorm over the batch needs more than one patch in training mode")
    torch.manual_seed(0)
    model = HSurfNet(SMALL).train(training)
    normal, weights = model(make_patches(batch, SMALL.patch_size))
    assert normal.shape == (batch, 3) and normal.dtype == torch.float32
    assert weights.shape == (batch, SMALL.patch_size // 4)
    assert torch.allclose(normal.norm(dim=-1), torch.ones(batch), atol=1e-5)
    assert bool(((weights > 0.01) & (weights < 1.01)).all())


def test_rejects_wrong_patch_shape() -> None:
    model = HSurfNet(SMALL).eval()
    with pytest.raises(ValueError, match="patches must have shape"):
        model(torch.zeros(2, SMALL.patch_size + 4, 3))
    with pytest.raises(ValueError, match="patches must have shape"):
        model(torch.zeros(SMALL.patch_size, 3))


@pytest.mark.parametrize(
    "cfg",
    [SMALL, ModelConfig(patch_size=96, knn=8, rpe_knn=12, la_stages=2, la_layers=4)],
    ids=["small", "other-shape"],
)
def test_matches_literal_published_computation(cfg: ModelConfig) -> None:
    """The reorganised forward equals the literal formulation, outputs and gradients."""
    torch.manual_seed(1)
    model = HSurfNet(cfg).double().train()
    x = make_patches(3, cfg.patch_size, seed=2, dtype=torch.float64)
    fast = model(x)
    ref = reference_forward(model, x)
    for a, b in zip(fast, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    params = list(model.parameters())
    g_fast = torch.autograd.grad(fast[0].sum() + fast[1].sum(), params)
    g_ref = torch.autograd.grad(ref[0].sum() + ref[1].sum(), params)
    for a, b in zip(g_fast, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)


def test_knn_indices_self_first_and_sorted() -> None:
    x = make_patches(2, 40, seed=3)
    idx = knn_indices(x, 6)
    assert idx.shape == (2, 40, 6) and idx.dtype == torch.int64
    assert torch.equal(idx[:, :, 0], torch.arange(40).expand(2, 40))
    d2 = ((x.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1).numpy()
    for b in range(2):
        np.fill_diagonal(d2[b], -1.0)
        expected = np.argsort(d2[b], axis=1, kind="stable")[:, :6]
        np.testing.assert_array_equal(idx[b].numpy(), expected)
    # Duplicate points: each still lists itself first.
    dup = torch.cat([x[:, :20], x[:, :20]], dim=1)
    assert torch.equal(knn_indices(dup, 3)[:, :, 0], torch.arange(40).expand(2, 40))


def test_gather_neighbours() -> None:
    x = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3)
    idx = torch.tensor([[[4, 0], [1, 1]], [[2, 3], [0, 4]]])
    out = gather_neighbours(x, idx)
    assert out.shape == (2, 2, 2, 3)
    for b in range(2):
        for i in range(2):
            for j in range(2):
                assert torch.equal(out[b, i, j], x[b, idx[b, i, j]])


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = HSurfNet(SMALL).train()
    x = make_patches(4, SMALL.patch_size, seed=4)
    gt = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    normal, weights = model(x)
    total, _ = hsurf_loss(normal, weights, x, gt)
    total.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert bool(torch.isfinite(p.grad).all()), name
        if name.endswith("weight"):
            assert float(p.grad.abs().sum()) > 0.0, name
    assert sum(float(p.grad.abs().sum()) for p in model.parameters()) > 0.0


# ---------------------------------------------------------------------------- loss
def _loss_numpy(pred, weights, patches, gt) -> tuple[float, float, float]:
    gt = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    sin = np.mean([np.linalg.norm(np.cross(p, g)) for p, g in zip(pred, gt, strict=True)])
    m = weights.shape[1]
    errs = []
    for b in range(len(pred)):
        d2 = np.array([np.dot(patches[b, i], gt[b]) ** 2 for i in range(m)])
        delta2 = max(0.05**2, 0.3 * d2.mean())
        errs.extend((weights[b] - np.exp(-d2 / delta2)) ** 2)
    weight = float(np.mean(errs))
    return 0.1 * sin + weight, float(sin), weight


def test_loss_against_hand_computation() -> None:
    rng = np.random.default_rng(5)
    patches = rng.normal(size=(2, 12, 3)) * [1.0, 1.0, 0.02]  # patch 0: thin, delta floor
    patches[1, :, 2] *= 20.0  # patch 1: thick, 0.3 * mean term wins
    pred = rng.normal(size=(2, 3))
    pred /= np.linalg.norm(pred, axis=1, keepdims=True)
    gt = np.array([[0.0, 0.01, 1.0], [0.2, -0.1, -2.0]])  # not unit, one flipped
    weights = rng.uniform(0.01, 1.01, size=(2, 3))
    t = {
        k: torch.tensor(v, dtype=torch.float64)
        for k, v in dict(pred=pred, weights=weights, patches=patches, gt=gt).items()
    }
    total, parts = hsurf_loss(t["pred"], t["weights"], t["patches"], t["gt"])
    e_total, e_sin, e_weight = _loss_numpy(pred, weights, patches, gt)
    assert float(parts["sin"]) == pytest.approx(e_sin, rel=1e-12)
    assert float(parts["weight"]) == pytest.approx(e_weight, rel=1e-12)
    assert float(total) == pytest.approx(e_total, rel=1e-12)
    # Both delta regimes are exercised.
    gtn = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    means = [np.mean((patches[b, :3] @ gtn[b]) ** 2) for b in range(2)]
    assert 0.3 * means[0] < 0.05**2 < 0.3 * means[1]
    # Unoriented: flipping either normal changes nothing.
    flipped, _ = hsurf_loss(-t["pred"], t["weights"], t["patches"], -t["gt"])
    assert float(flipped) == pytest.approx(float(total), rel=1e-12)


def test_loss_zero_for_perfect_prediction() -> None:
    patches = torch.zeros(1, 8, 3)
    patches[0, :, :2] = torch.randn(8, 2)  # exact plane z = 0
    gt = torch.tensor([[0.0, 0.0, 1.0]])
    total, parts = hsurf_loss(gt.clone(), torch.ones(1, 2), patches, gt)
    assert float(total) == pytest.approx(0.0, abs=1e-7)
    assert float(parts["weight"]) == pytest.approx(0.0, abs=1e-7)


def test_loss_shape_errors() -> None:
    with pytest.raises(ValueError):
        hsurf_loss(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 16, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError):
        hsurf_loss(torch.zeros(2, 3), torch.zeros(2, 20), torch.zeros(2, 16, 3), torch.zeros(2, 3))


# ---------------------------------------------------------------------------- config
@pytest.mark.parametrize("cfg", [ModelConfig(), SMALL, ModelConfig(shift_channels=[64, 96, 96])])
def test_config_round_trip(cfg: ModelConfig) -> None:
    data = json.loads(json.dumps(cfg.to_dict()))
    back = ModelConfig.from_dict(data)
    assert back == cfg and hash(back) == hash(cfg)
    assert isinstance(back.shift_channels, tuple)


def test_config_defaults_are_published() -> None:
    cfg = ModelConfig()
    assert (cfg.patch_size, cfg.knn, cfg.rpe_knn, cfg.num_out) == (700, 16, 16, 175)
    assert cfg.la_stage_channels == 60 and cfg.code_dim == 128 and cfg.condition_dim == 67


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"patch_size": 702}, "divisible by 4"),
        ({"patch_size": 60}, "4 \\* knn"),
        ({"knn": 0}, "knn must be >= 1"),
        ({"patch_size": 64.0}, "must be an int"),
        ({"patch_size": 64, "rpe_knn": 65}, "rpe_knn"),
        ({"la_layers": 1}, "la_layers"),
        ({"shift_channels": (256, 512)}, "exactly 3"),
        ({"code_channels": ()}, "at least one"),
        ({"fit_blocks": True}, "must be an int"),
    ],
)
def test_invalid_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ModelConfig(**kwargs)


def test_config_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({"patch_size": 64, "dropout": 0.1})


# ---------------------------------------------------------------------------- ONNX
def test_onnx_export_matches_pytorch(tmp_path) -> None:
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = HSurfNet(SMALL)
    with torch.no_grad():  # non-trivial BatchNorm running statistics
        for seed in range(3):
            model(make_patches(8, SMALL.patch_size, seed=10 + seed))
    model.eval()
    path = tmp_path / "hsurf_small.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated
        torch.onnx.export(
            model,
            (make_patches(2, SMALL.patch_size),),
            str(path),
            input_names=["patches"],
            output_names=["normals", "weights"],
            dynamic_axes={
                "patches": {0: "batch"},
                "normals": {0: "batch"},
                "weights": {0: "batch"},
            },
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    assert proto.opset_import[0].version == 17
    assert [i.name for i in proto.graph.input] == ["patches"]
    assert [o.name for o in proto.graph.output] == ["normals", "weights"]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 5):
        x = make_patches(batch, SMALL.patch_size, seed=20 + batch)
        with torch.no_grad():
            ref_n, ref_w = model(x)
        got_n, got_w = sess.run(None, {"patches": x.numpy()})
        assert got_n.shape == (batch, 3) and got_w.shape == (batch, SMALL.patch_size // 4)
        np.testing.assert_allclose(got_n, ref_n.numpy(), atol=1e-4)
        np.testing.assert_allclose(got_w, ref_w.numpy(), atol=1e-4)
