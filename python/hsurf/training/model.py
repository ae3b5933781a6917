"""HSurf-Net (Li et al., NeurIPS 2022) in PyTorch.

Layout: every per-point or per-pair layer is a ``Linear`` over the last (channel) axis of a
flattened ``(rows, C)`` tensor, with ``BatchNorm1d`` over the rows.  That is the same
computation as the published 1x1 convolutions with BatchNorm1d/2d (statistics over every
point or (point, neighbour) pair), laid out for fast CPU GEMMs.

Where a layer's input is the concatenation of a per-pair part and a part shared by many rows
(a per-point code tiled over neighbours, a per-patch global feature tiled over points), the
layer's weight matrix is split by input columns and the shared part is multiplied once per
distinct row.  Parameters and their input-column order are the published ones; only the
arithmetic is reorganised.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from .batch_norm import batch_norm_train
from .config import ModelConfig

__all__ = [
    "HSurfNet",
    "expand_gather",
    "gather_neighbours",
    "knn_indices",
    "reference_forward",
]

#: neighbour gather: x (B, N, C), idx (B, M, k) -> (B, M, k, C).
GroupFn = Callable[[Tensor, Tensor], Tensor]


# ---------------------------------------------------------------------------- helpers
def knn_indices(pos: Tensor, k: int) -> Tensor:
    """Indices of the ``k`` nearest points of every point, itself first.

    pos: (B, N, 3) float (distances always in float32).  Returns (B, N, k) int64; column 0
    is the point itself (forced, so duplicate points cannot displace it), the rest sorted by
    squared distance.
    Uses the expanded-square formula (exports to ONNX, unlike ``torch.cdist``).
    """
    n = pos.shape[1]
    # Always float32: under bf16 autocast the distance matmul would change the neighbour sets.
    with torch.autocast(device_type=pos.device.type, enabled=False):
        pos = pos.float()
        sq = (pos * pos).sum(dim=-1)  # (B, N)
        d2 = sq.unsqueeze(2) + sq.unsqueeze(1) - 2.0 * torch.bmm(pos, pos.transpose(1, 2))
        ar = torch.arange(n, device=pos.device)
        eye = ar.unsqueeze(1) == ar.unsqueeze(0)  # (N, N) bool
        d2 = d2.masked_fill(eye, -1.0)
        return torch.topk(d2, k, dim=2, largest=False, sorted=True).indices


def gather_neighbours(x: Tensor, idx: Tensor) -> Tensor:
    """Index-gather neighbour features.

    x: (B, N, C) float; idx: (B, M, k) int64 in [0, N).  Returns (B, M, k, C).
    Memory and backward cost are O(B * M * k * C); no (B, M, N, C) tensor is formed.
    """
    b, m, k = idx.shape
    c = x.shape[2]
    index = idx.reshape(b, m * k, 1).expand(-1, -1, c)
    return torch.gather(x, 1, index).reshape(b, m, k, c)


#: On CPU, training-mode BatchNorm over at most this many channels runs through
#: :func:`~hsurf.training.batch_norm.batch_norm_train` (PyTorch's kernels are slow for so few
#: channels: the 12-channel kNN edge tensors); 0 turns that off.
FUSED_BATCH_NORM_MAX_CHANNELS = 16
#: On CPU, the local aggregation stages run in float32 under bf16 autocast: their GEMMs are
#: tiny (at most 72 input and 24 output channels), and in float32 their edge tensors skip
#: bf16's casts and slower elementwise kernels. False: they follow autocast like the others.
FLOAT32_EDGES_ON_CPU = True


def _batch_norm(bn: nn.BatchNorm1d, y: Tensor, relu: bool = False) -> Tensor:
    """BatchNorm over all leading axes of y (..., C), statistics per channel; then ReLU when
    ``relu``.

    In training, tensors of few channels on CPU go through :func:`batch_norm_train`; others
    are handed to the kernel as a (1, C, rows, 1) channels-last view of the (rows, C) data
    (same memory, no copy), which the CPU kernels process faster than a 2-D input.
    """
    shape = y.shape
    y2 = y.reshape(-1, shape[-1])
    if bn.training and bn.momentum is not None and bn.track_running_stats:
        if y.device.type == "cpu" and shape[-1] <= FUSED_BATCH_NORM_MAX_CHANNELS:
            return batch_norm_train(bn, y2, relu=relu).reshape(shape)
        assert bn.num_batches_tracked is not None
        bn.num_batches_tracked.add_(1)
        out = nnf.batch_norm(
            y2.t().unsqueeze(0).unsqueeze(-1),
            bn.running_mean,
            bn.running_var,
            bn.weight,
            bn.bias,
            True,
            bn.momentum,
            bn.eps,
        )
        out = out.squeeze(-1).squeeze(0).t().reshape(shape)
    else:
        out = bn(y2).reshape(shape)
    return nnf.relu(out) if relu else out


def _bn_relu(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
    """ReLU(BN(x)) for x of shape (..., C)."""
    return _batch_norm(bn, x, relu=True)


class _Dense(nn.Module):
    """Linear over the last axis, optional BatchNorm over all leading axes, optional ReLU.

    The published Conv1D / FC / LinearLayer units: (..., Cin) -> (..., Cout).
    """

    def __init__(self, cin: int, cout: int, bn: bool = True, relu: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(cin, cout)
        self.bn = nn.BatchNorm1d(cout) if bn else None
        self.relu = relu

    def post(self, y: Tensor) -> Tensor:
        """BatchNorm + ReLU of a pre-activation ``y`` of shape (..., Cout)."""
        if self.bn is not None:
            return _batch_norm(self.bn, y, relu=self.relu)
        return nnf.relu(y) if self.relu else y

    def forward(self, x: Tensor) -> Tensor:
        return self.post(self.linear(x))


# ---------------------------------------------------------------------------- space transformation
class LocalAggregation(nn.Module):
    """One Local Aggregation Layer: per-point transform, dense block over kNN edges, max.

    Published form (c = la_channels, g = la_growth, L = la_layers), per edge (i, j):
    e = [p_j - p_i, x_j - x_i] in stage 0, [x_i, x_j, x_j - x_i] later;
    y_1 = [f_1(e), x_i]; y_l = [f_l(y_{l-1}), y_{l-1}] (f_L without BN/ReLU); out = max_j y_L,
    width c + L * g.

    Computed exactly but without tiling x_i over the k neighbours: f_1's linear part is split
    into a per-point term and a gathered per-neighbour term (linearity), and the x_i columns of
    every later layer's input, and of the output, are per-point (max over j of x_i is x_i).
    Only g-wide tensors exist per edge.
    """

    def __init__(self, cin: int, cfg: ModelConfig, first: bool) -> None:
        super().__init__()
        c, g = cfg.la_channels, cfg.la_growth
        self.first = first
        self.channels = c
        self.growth = g
        self.trans = _Dense(cin, c)
        self.layer_first = _Dense(c + 3 if first else 3 * c, g)
        self.layers_mid = nn.ModuleList(_Dense(c + i * g, g) for i in range(1, cfg.la_layers - 1))
        self.layer_last = _Dense(c + (cfg.la_layers - 1) * g, g, bn=False, relu=False)
        self.out_channels = c + cfg.la_layers * g

    def forward(self, x: Tensor, pos: Tensor, idx: Tensor, group: GroupFn) -> Tensor:
        """x: (B, N, Cin), pos: (B, N, 3), idx: (B, N, k) -> (B, N, Cout).

        Under CPU autocast the stage runs in float32 (:data:`FLOAT32_EDGES_ON_CPU`)."""
        if FLOAT32_EDGES_ON_CPU and x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return self._forward(x.float(), pos.float(), idx, group)
        return self._forward(x, pos, idx, group)

    def _forward(self, x: Tensor, pos: Tensor, idx: Tensor, group: GroupFn) -> Tensor:
        c = self.channels
        x = self.trans(x)  # (B, N, c)
        w, b = self.layer_first.linear.weight, self.layer_first.linear.bias
        if self.first:
            # W [p_j - p_i, x_j - x_i] = v_j - v_i with v = W [p, x].
            v = nnf.linear(torch.cat([pos, x], dim=-1), w)  # (B, N, g)
            pre = group(v, idx) - (v - b).unsqueeze(2)
        else:
            # W_a x_i + W_b x_j + W_c (x_j - x_i) = (W_a - W_c) x_i + (W_b + W_c) x_j.
            wa, wb, wc = w[:, :c], w[:, c : 2 * c], w[:, 2 * c :]
            u = nnf.linear(x, wa - wc, b)
            pre = group(nnf.linear(x, wb + wc), idx) + u.unsqueeze(2)
        pair = self.layer_first.post(pre)  # (B, N, k, g): [f_1]
        pooled = [pair.max(dim=2).values]
        for layer in [*self.layers_mid, self.layer_last]:
            w, b = layer.linear.weight, layer.linear.bias
            npair = pair.shape[-1]  # input columns: [f_l, ..., f_1 | x_i]
            pre = nnf.linear(pair, w[:, :npair]) + nnf.linear(x, w[:, npair:], b).unsqueeze(2)
            f = layer.post(pre)
            pooled.insert(0, f.max(dim=2).values)
            if layer is not self.layer_last:
                pair = torch.cat([f, pair], dim=-1)
        return torch.cat([*pooled, x], dim=-1)  # [max f_L, ..., max f_1, x]


class GlobalShiftLayer(nn.Module):
    """Global Shift Layer: G_{s+1,i} = U([V(max_j conv_in(G_s,j)), (g_prev), G_s,i]).

    conv_in: C -> 2C (BN, ReLU), max over the N_s points, FC 2C -> C/2 (BN, ReLU); the global
    code (and optionally the previous layer's) is concatenated to the first N_{s+1} points and
    mapped by conv_out to ``cout`` (BN, ReLU).
    """

    def __init__(self, cin: int, cout: int, prev_global: int = 0) -> None:
        super().__init__()
        self.conv_in = _Dense(cin, 2 * cin)
        self.fc = _Dense(2 * cin, cin // 2)
        self.global_dim = cin // 2
        self.prev_global = prev_global
        self.conv_out = _Dense(self.global_dim + prev_global + cin, cout)

    def forward(self, x: Tensor, n_out: int, prev: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x: (B, N_s, C), prev: (B, C_prev) or None -> ((B, n_out, cout), (B, C/2))."""
        glob = self.fc(self.conv_in(x).max(dim=1).values)  # (B, C/2)
        shared = glob if prev is None else torch.cat([glob, prev], dim=-1)
        # conv_out on [shared, x]: split the weight by input columns, shared part once per patch.
        w, b = self.conv_out.linear.weight, self.conv_out.linear.bias
        ns = shared.shape[1]
        y = nnf.linear(x[:, :n_out], w[:, ns:]) + nnf.linear(shared, w[:, :ns], b).unsqueeze(1)
        return self.conv_out.post(y), glob


class SpaceTransformation(nn.Module):
    """Local aggregation stages + 1x1 conv + 3 global shift layers + 1x1 convs -> G (B, M, C)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        stages = []
        cin = 3
        for s in range(cfg.la_stages):
            stage = LocalAggregation(cin, cfg, first=(s == 0))
            stages.append(stage)
            cin = stage.out_channels
        self.stages = nn.ModuleList(stages)
        self.conv_la = _Dense(cin, cfg.la_out_channels)
        c0 = cfg.la_out_channels
        c1, c2, c3 = cfg.shift_channels
        self.shift_1 = GlobalShiftLayer(c0, c1)
        self.shift_2 = GlobalShiftLayer(c1, c2, prev_global=c0 // 2)
        self.shift_3 = GlobalShiftLayer(c2, c3)
        convs = []
        cin = c3
        for cout in cfg.code_channels:
            convs.append(_Dense(cin, cout))
            cin = cout
        self.code_convs = nn.Sequential(*convs)
        self.num_out = cfg.num_out

    def forward(self, pos: Tensor, idx: Tensor, group: GroupFn) -> Tensor:
        """pos: (B, N, 3), idx: (B, N, k) (self excluded) -> G (B, M, code_dim)."""
        x = pos
        for stage in self.stages:
            x = stage(x, pos, idx, group)
        x = self.conv_la(x)
        m = self.num_out
        x, g1 = self.shift_1(x, 2 * m)
        x, _ = self.shift_2(x, m, g1)
        x, _ = self.shift_3(x, m)
        return self.code_convs(x)


# ---------------------------------------------------------------------------- surface fitting
class ResidualBlock(nn.Module):
    """out = x + conv(ReLU(BN(conv(ReLU(BN(x)))))) + fc_c(cond)."""

    def __init__(self, width: int, cond_dim: int) -> None:
        super().__init__()
        self.bn_1 = nn.BatchNorm1d(width)
        self.conv_1 = nn.Linear(width, width)
        self.bn_2 = nn.BatchNorm1d(width)
        self.conv_2 = nn.Linear(width, width)
        self.fc_c = nn.Linear(cond_dim, width)

    def forward(self, x: Tensor, cond_proj: Tensor) -> Tensor:
        """x: (..., W); cond_proj: fc_c(cond) already computed, broadcastable to x."""
        dx = self.conv_1(_bn_relu(self.bn_1, x))
        dx = self.conv_2(_bn_relu(self.bn_2, dx))
        return x + dx + cond_proj


class HyperSurfaceFitting(nn.Module):
    """Conditioned residual MLP over (point, neighbour) pairs, input [C_ij, G_i], max over K.

    conv_p: (3 + rpe) + code -> W; ``fit_blocks`` residual blocks each conditioned on the same
    input; BN-ReLU-conv to W; max over the K neighbours.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.fit_channels
        self.cond_pair = cfg.condition_dim
        cond = cfg.condition_dim + cfg.code_dim
        self.conv_p = nn.Linear(cond, w)
        self.blocks = nn.ModuleList(ResidualBlock(w, cond) for _ in range(cfg.fit_blocks))
        self.bn_out = nn.BatchNorm1d(w)
        self.conv_out = nn.Linear(w, cfg.out_channels)
        self.width = w

    def forward(self, c: Tensor, g: Tensor) -> Tensor:
        """c: (B, M, K, 3 + rpe) condition code, g: (B, M, code) -> (B, M, out)."""
        # All layers that read the input [C, G] (conv_p and every fc_c) as one GEMM on the
        # per-pair part C and one on the per-point part G (G is the same for all K pairs).
        layers = [self.conv_p, *(blk.fc_c for blk in self.blocks)]
        weight = torch.cat([lay.weight for lay in layers], dim=0)  # (L*W, cond)
        bias = torch.cat([lay.bias for lay in layers], dim=0)
        cp = self.cond_pair
        proj = nnf.linear(c, weight[:, :cp]) + nnf.linear(g, weight[:, cp:], bias).unsqueeze(2)
        projs = torch.split(proj, self.width, dim=-1)  # each (B, M, K, W)
        net = projs[0]
        for blk, p in zip(self.blocks, projs[1:], strict=True):
            net = blk(net, p)
        out = self.conv_out(_bn_relu(self.bn_out, net))  # (B, M, K, out)
        return out.max(dim=2).values


# ---------------------------------------------------------------------------- full model


class HSurfNet(nn.Module):
    """HSurf-Net normal estimator.

    forward(patches) with patches float32 (B, P, 3): centred on the query (row 0 = origin),
    scaled to the unit ball, in the PCA frame, sorted nearest first.
    Returns ``(normal, weights)``: normal (B, 3) unit length (unoriented, in the patch frame);
    weights (B, M), M = P // 4, w_i = 0.01 + sigmoid(.) of the M nearest points. With
    ``cfg.point_head`` a third item: unit normals (B, M, 3) of the M nearest points (patch frame).
    Batch size 1 needs ``eval()`` (the global FC layers use BatchNorm over the batch).
    """

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else ModelConfig()
        cfg = self.cfg
        self.space = SpaceTransformation(cfg)
        self.rpe = nn.Sequential(
            nn.Linear(3, cfg.rpe_hidden), nn.ReLU(), nn.Linear(cfg.rpe_hidden, cfg.rpe_channels)
        )
        self.fitting = HyperSurfaceFitting(cfg)
        c = cfg.out_channels
        self.out_1 = _Dense(c, c)
        self.out_w = nn.Linear(c, 1)
        self.out_2 = _Dense(c, c)
        self.out_n = nn.Linear(c, 3)
        if cfg.point_head:
            self.point_1 = _Dense(c, c)
            self.point_n = nn.Linear(c, 3)

    def group(self, x: Tensor, idx: Tensor) -> Tensor:
        """Neighbour gather (B, N, C), (B, M, k) -> (B, M, k, C); override to change strategy."""
        return gather_neighbours(x, idx)

    def forward(self, patches: Tensor) -> tuple[Tensor, ...]:
        cfg = self.cfg
        pos = patches
        if pos.dim() != 3 or pos.shape[1] != cfg.patch_size or pos.shape[2] != 3:
            raise ValueError(
                f"patches must have shape (B, {cfg.patch_size}, 3), got {tuple(pos.shape)}"
            )
        m = cfg.num_out
        k_all = max(cfg.knn + 1, cfg.rpe_knn)
        idx = knn_indices(pos, k_all)  # (B, N, k_all), self first

        # Space Transformation -> global location code G of the M nearest points.
        g = self.space(pos, idx[:, :, 1 : cfg.knn + 1], self.group)  # (B, M, code)

        # Relative Position Encoding -> condition code C (self is neighbour 0: r = 0).
        nn_pos = self.group(pos, idx[:, :m, : cfg.rpe_knn])  # (B, M, K, 3)
        rel = nn_pos - pos[:, :m].unsqueeze(2)
        cond = torch.cat([rel, self.rpe(rel)], dim=-1)  # (B, M, K, 3 + rpe)

        # Hyper Surface Fitting + Output Module (weighted max pooling).
        feat = self.out_1(self.fitting(cond, g))  # (B, M, C)
        weights = 0.01 + torch.sigmoid(self.out_w(feat))  # (B, M, 1)
        pooled = self.out_2(feat * weights).max(dim=1).values  # (B, C)
        normal = nnf.normalize(self.out_n(pooled), p=2.0, dim=-1)
        if not cfg.point_head:
            return normal, weights.squeeze(-1)
        # Patch-to-patch head: a normal for each of the M nearest points, (B, M, 3).
        point_normals = nnf.normalize(self.out_n_points(feat), p=2.0, dim=-1)
        return normal, weights.squeeze(-1), point_normals

    def out_n_points(self, feat: Tensor) -> Tensor:
        """Point-head output (B, M, 3), not normalised, from per-point features (B, M, C)."""
        return self.point_n(self.point_1(feat))


# ---------------------------------------------------------------------------- reference path
def expand_gather(x: Tensor, idx: Tensor) -> Tensor:
    """Naive neighbour gather through an expanded (B, M, N, C) view (as in common point-cloud
    code); its backward materialises a (B, M, N, C) gradient.  For tests and benchmarks only.
    """
    b, n, c = x.shape
    _, m, k = idx.shape
    return torch.gather(x.unsqueeze(1).expand(b, m, n, c), 2, idx.unsqueeze(3).expand(b, m, k, c))


def reference_forward(
    model: HSurfNet, patches: Tensor, group: GroupFn = expand_gather
) -> tuple[Tensor, Tensor]:
    """The published computation, written literally (tiled x_i, concatenated edge features,
    [C, G] tiled over neighbours), with the parameters of ``model``.

    Slow; used to check :meth:`HSurfNet.forward` and as the naive benchmark baseline.
    patches: (B, P, 3) -> (normal (B, 3), weights (B, M)).
    """
    cfg = model.cfg
    pos = patches
    m = cfg.num_out
    idx = knn_indices(pos, max(cfg.knn + 1, cfg.rpe_knn))
    nbr = idx[:, :, 1 : cfg.knn + 1]
    x = pos
    for stage in model.space.stages:
        assert isinstance(stage, LocalAggregation)
        x = stage.trans(x)
        x_j = group(x, nbr)
        x_i = x.unsqueeze(2).expand_as(x_j)
        if stage.first:
            edge = torch.cat([group(pos, nbr) - pos.unsqueeze(2), x_j - x_i], dim=-1)
        else:
            edge = torch.cat([x_i, x_j, x_j - x_i], dim=-1)
        y = torch.cat([stage.layer_first(edge), x_i], dim=-1)
        for layer in stage.layers_mid:
            y = torch.cat([layer(y), y], dim=-1)
        x = torch.cat([stage.layer_last(y), y], dim=-1).max(dim=2).values
    space = model.space
    x = space.conv_la(x)

    def shift(
        layer: GlobalShiftLayer, x: Tensor, n_out: int, prev: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        glob = layer.fc(layer.conv_in(x).max(dim=1).values)
        parts = [glob] if prev is None else [glob, prev]
        tiled = [p.unsqueeze(1).expand(-1, n_out, -1) for p in parts]
        return layer.conv_out(torch.cat([*tiled, x[:, :n_out]], dim=-1)), glob

    x, g1 = shift(space.shift_1, x, 2 * m, None)
    x, _ = shift(space.shift_2, x, m, g1)
    x, _ = shift(space.shift_3, x, m, None)
    g = space.code_convs(x)  # (B, M, code)

    rel = group(pos, idx[:, :m, : cfg.rpe_knn]) - pos[:, :m].unsqueeze(2)
    cond = torch.cat([rel, model.rpe(rel)], dim=-1)
    xc = torch.cat([cond, g.unsqueeze(2).expand(-1, -1, cond.shape[2], -1)], dim=-1)
    fit = model.fitting
    net = fit.conv_p(xc)
    for blk in fit.blocks:
        assert isinstance(blk, ResidualBlock)
        dx = blk.conv_2(_bn_relu(blk.bn_2, blk.conv_1(_bn_relu(blk.bn_1, net))))
        net = net + dx + blk.fc_c(xc)
    feat = fit.conv_out(_bn_relu(fit.bn_out, net)).max(dim=2).values

    feat = model.out_1(feat)
    weights = 0.01 + torch.sigmoid(model.out_w(feat))
    pooled = model.out_2(feat * weights).max(dim=1).values
    return nnf.normalize(model.out_n(pooled), p=2.0, dim=-1), weights.squeeze(-1)
