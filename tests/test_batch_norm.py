"""Tests of the training-mode BatchNorm used for few-channel tensors on CPU, and of the local
aggregation stages running in float32 under bf16 autocast."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

import hsurf.training.model as model_module  # noqa: E402
from hsurf.training.batch_norm import batch_norm_train  # noqa: E402
from hsurf.training.config import ModelConfig  # noqa: E402
from hsurf.training.model import HSurfNet, gather_neighbours, knn_indices  # noqa: E402


def batch_norms(channels: int, dtype: torch.dtype) -> tuple[torch.nn.BatchNorm1d, ...]:
    """Two BatchNorm1d with the same random affine parameters and running statistics."""
    gen = torch.Generator().manual_seed(channels)
    first = torch.nn.BatchNorm1d(channels, momentum=0.3).to(dtype)
    with torch.no_grad():
        first.weight.copy_(torch.rand(channels, generator=gen) + 0.5)
        first.bias.copy_(torch.randn(channels, generator=gen))
        first.running_mean.copy_(torch.randn(channels, generator=gen))
        first.running_var.copy_(torch.rand(channels, generator=gen) + 0.5)
    second = torch.nn.BatchNorm1d(channels, momentum=0.3).to(dtype)
    second.load_state_dict(first.state_dict())
    return first.train(), second.train()


def inputs(rows: int, channels: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """x (rows, C) with per-channel offsets larger than the spread, and an upstream gradient."""
    gen = torch.Generator().manual_seed(rows)
    offsets = 4.0 * torch.randn(channels, generator=gen)
    x = torch.randn(rows, channels, generator=gen) * 0.7 + offsets
    return x.to(dtype), torch.randn(rows, channels, generator=gen).to(dtype)


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize(("rows", "channels"), [(4096, 12), (1001, 12), (250, 5), (96, 128)],
                         ids=["fold16", "fold1", "odd", "wide"])
def test_matches_torch_batch_norm_in_float64(rows, channels, relu):
    ours, theirs = batch_norms(channels, torch.float64)
    x, grad = inputs(rows, channels, torch.float64)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya = batch_norm_train(ours, xa, relu=relu)
    yb = theirs(xb)
    yb = torch.relu(yb) if relu else yb
    ya.backward(grad)
    yb.backward(grad)
    torch.testing.assert_close(ya, yb, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(ours.weight.grad, theirs.weight.grad, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ours.bias.grad, theirs.bias.grad, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ours.running_mean, theirs.running_mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ours.running_var, theirs.running_var, rtol=1e-12, atol=1e-12)
    assert int(ours.num_batches_tracked) == int(theirs.num_batches_tracked) == 1
    if relu:
        assert float(ya.detach().min()) == 0.0  # the ReLU is applied


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_lower_precision_input_keeps_its_dtype_and_agrees(dtype):
    ours, reference = batch_norms(12, torch.float64)
    ours.float()
    x, grad = inputs(8192, 12, torch.float64)
    xa = x.to(dtype).requires_grad_()
    xr = x.to(dtype).double().requires_grad_()  # the same rounded input, in float64
    ya = batch_norm_train(ours, xa, relu=True)
    yr = torch.relu(reference(xr))
    ya.backward(grad.to(dtype))
    yr.backward(grad.to(dtype).double())
    assert ya.dtype == dtype and xa.grad is not None and xa.grad.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-2  # bf16 keeps 8 significant bits
    for got, want in [(ya, yr), (xa.grad, xr.grad)]:
        error = (got.detach().double() - want.detach()).norm() / want.detach().norm()
        assert float(error) < tol
    # statistics and parameter gradients are accumulated in float32, whatever the input
    torch.testing.assert_close(ours.running_mean.double(), reference.running_mean, rtol=1e-5,
                               atol=1e-6)
    torch.testing.assert_close(ours.weight.grad.double(), reference.weight.grad, rtol=1e-4,
                               atol=1e-3)


def test_rejects_what_it_cannot_compute():
    with pytest.raises(ValueError, match="affine"):
        batch_norm_train(torch.nn.BatchNorm1d(4, affine=False), torch.randn(8, 4))
    with pytest.raises(ValueError, match="affine"):
        batch_norm_train(torch.nn.BatchNorm1d(4, track_running_stats=False), torch.randn(8, 4))
    bn = torch.nn.BatchNorm1d(4)
    for bad in (torch.randn(8, 3), torch.randn(1, 4), torch.randn(2, 4, 1)):
        with pytest.raises(ValueError, match="expected x of shape"):
            batch_norm_train(bn, bad)


def test_network_with_and_without_it_agrees(monkeypatch):
    """HSurfNet in training mode gives the same outputs, gradients and running statistics
    whether its few-channel BatchNorms use batch_norm_train or PyTorch's kernel."""
    cfg = ModelConfig(patch_size=64, point_head=1)
    torch.manual_seed(3)
    base = HSurfNet(cfg).double().train()
    patches = torch.randn(4, 64, 3, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.1])
    patches[:, 0] = 0.0
    patches = patches[torch.arange(4)[:, None], patches.norm(dim=-1).argsort(dim=1)]
    patches = patches / patches.norm(dim=-1).amax(dim=1).view(-1, 1, 1)
    results = []
    for channels in (16, 0):
        monkeypatch.setattr(model_module, "FUSED_BATCH_NORM_MAX_CHANNELS", channels)
        net = HSurfNet(cfg).double().train()
        net.load_state_dict(base.state_dict())
        outputs = net(patches)
        grads = torch.autograd.grad(sum(o.sum() for o in outputs), list(net.parameters()))
        results.append((outputs, grads, {k: v.clone() for k, v in net.state_dict().items()}))
    (out_a, grad_a, state_a), (out_b, grad_b, state_b) = results
    for a, b in zip(out_a, out_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    for a, b in zip(grad_a, grad_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)
    for key in state_a:
        torch.testing.assert_close(state_a[key], state_b[key], rtol=1e-9, atol=1e-10)


def test_local_aggregation_runs_in_float32_under_bf16_autocast(monkeypatch):
    cfg = ModelConfig(patch_size=64)
    torch.manual_seed(4)
    net = HSurfNet(cfg).train()
    stage = net.space.stages[0]
    pos = torch.randn(2, 64, 3)
    idx = knn_indices(pos, cfg.knn + 1)[:, :, 1:]
    plain = stage(pos, pos, idx, gather_neighbours)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under_autocast = stage(pos, pos, idx, gather_neighbours)
        monkeypatch.setattr(model_module, "FLOAT32_EDGES_ON_CPU", False)
        in_bf16 = stage(pos, pos, idx, gather_neighbours)
    assert under_autocast.dtype == torch.float32
    torch.testing.assert_close(under_autocast, plain, rtol=0, atol=0)
    assert not torch.equal(in_bf16.float(), plain)  # with the switch off, bf16 GEMMs ran
