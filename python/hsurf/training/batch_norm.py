"""Training-mode BatchNorm, optionally fused with ReLU, over the rows of a (rows, C) tensor.

The network's kNN edge tensors are wide and have few channels: (B * N * k, 12) in the local
aggregation stages, 358,400 x 12 for a batch of 32 patches of 700 points. PyTorch's CPU
BatchNorm kernels are slow at so few channels (forward and backward of that tensor with a
ReLU: 58 ms in float32 on 2 threads here, 15 ms with :func:`batch_norm_train`). This version
folds the rows into a (rows / f, f * C) view, so that every pass is a plain vectorised
whole-tensor operation, sums each channel's f columns, accumulates statistics and gradients in
float32 (float64 for float64 input), and applies (and differentiates) the ReLU in the same pass.

It computes what ``nn.BatchNorm1d`` in training mode computes (batch mean and biased
variance in the normalisation; running statistics updated with ``momentum`` and the unbiased
variance; the batch count incremented), to float32 rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["batch_norm_train"]


def _fold(rows: int, channels: int) -> int:
    """Rows per row of the folded (rows / f, f * C) view: the largest f in 16, 8, 4, 2 that
    divides ``rows`` with f * C <= 256, else 1."""
    for fold in (16, 8, 4, 2):
        if rows % fold == 0 and fold * channels <= 256:
            return fold
    return 1


def _channel_sums(folded: Tensor, fold: int) -> Tensor:
    """(C,) per-channel sums of a folded (rows / f, f * C) tensor."""
    return folded.sum(0).view(fold, -1).sum(0)


class _BatchNormFunction(torch.autograd.Function):
    """(y, mean, var) with y = [relu](weight * (x - mean) / sqrt(var + eps) + bias)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, x: Tensor, weight: Tensor, bias: Tensor, eps: float, relu: bool
    ) -> tuple[Tensor, Tensor, Tensor]:
        rows, channels = x.shape
        fold = _fold(rows, channels)
        acc = torch.promote_types(x.dtype, torch.float32)
        xf = x.reshape(rows // fold, fold * channels).to(acc)
        mean = _channel_sums(xf, fold) / rows
        centred = xf - mean.repeat(fold)
        var = _channel_sums(centred.square(), fold) / rows
        rstd = torch.rsqrt(var + eps)
        y = torch.addcmul(bias.to(acc).repeat(fold), centred, (weight.to(acc) * rstd).repeat(fold))
        if relu:
            y.clamp_min_(0.0)
        y = y.to(x.dtype)
        ctx.save_for_backward(x, y, weight, mean, rstd)
        ctx.fold, ctx.relu = fold, relu
        return y.view(rows, channels), mean, var

    @staticmethod
    def backward(  # type: ignore[override]
        ctx, grad_y: Tensor, _grad_mean: Tensor, _grad_var: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, None, None]:
        x, y, weight, mean, rstd = ctx.saved_tensors
        fold = ctx.fold
        rows, channels = x.shape
        grad = grad_y.reshape(rows // fold, fold * channels)
        if ctx.relu:
            grad = torch.ops.aten.threshold_backward(grad, y, 0.0)
        grad = grad.to(mean.dtype)
        xhat = (x.reshape(rows // fold, fold * channels).to(mean.dtype) - mean.repeat(fold)) \
            * rstd.repeat(fold)
        grad_bias = _channel_sums(grad, fold)
        grad_weight = _channel_sums(grad * xhat, fold)
        # dx = weight * rstd * (grad - mean(grad) - xhat * mean(grad * xhat))
        a = weight.to(mean.dtype) * rstd
        dx = torch.addcmul((-a * grad_bias / rows).repeat(fold), xhat,
                           (-a * grad_weight / rows).repeat(fold))
        dx.addcmul_(grad, a.repeat(fold))
        return (dx.to(x.dtype).view(rows, channels), grad_weight.to(weight.dtype),
                grad_bias.to(weight.dtype), None, None)


def batch_norm_train(bn: nn.BatchNorm1d, x: Tensor, relu: bool = False) -> Tensor:
    """``bn`` in training mode over the rows of x (rows, C), then ReLU when ``relu``.

    x: any floating dtype (the result has it); updates ``bn``'s running statistics and batch
    count. Needs an affine ``bn`` with running statistics and a momentum, and rows >= 2.
    """
    if (bn.weight is None or bn.bias is None or bn.running_mean is None
            or bn.running_var is None or bn.num_batches_tracked is None or bn.momentum is None):
        raise ValueError("batch_norm_train needs an affine BatchNorm with running statistics "
                         "and a momentum")
    if x.dim() != 2 or x.shape[1] != bn.num_features or x.shape[0] < 2:
        raise ValueError(f"batch_norm_train: expected x of shape (rows >= 2, "
                         f"{bn.num_features}), got {tuple(x.shape)}")
    y, mean, var = _BatchNormFunction.apply(x.contiguous(), bn.weight, bn.bias, bn.eps, relu)
    with torch.no_grad():
        rows, momentum = x.shape[0], bn.momentum
        bn.running_mean.mul_(1.0 - momentum).add_(mean, alpha=momentum)
        bn.running_var.mul_(1.0 - momentum).add_(var * (rows / (rows - 1)), alpha=momentum)
        bn.num_batches_tracked.add_(1)
    return y
