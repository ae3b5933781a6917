"""A lean, inference-only form of :class:`HSurfNet` for export and fast CPU inference.

``lean_module(model)`` returns a module with the same outputs as ``model.eval()`` (float32,
equal up to rounding, ~1e-6) whose graph suits ONNX Runtime's CPU kernels:

- every eval-mode BatchNorm is folded into the Linear before it (in float64); the
  pre-activation BatchNorms of the fitting module (BN -> ReLU -> Linear) fold into the next
  Linear's input columns, the residual stream carrying their offsets (see :class:`_LeanFitting`),
  or stay one per-channel scale and shift when a scale is not positive;
- every feature tensor is 2-D ``(rows, C)``, so each layer exports as one ``Gemm`` with its
  bias (ONNX Runtime fuses ``Gemm + Relu``); rows = patches * points (* neighbours);
- neighbours are fetched with one flat ``Gather`` of rows (the batch offset added to the kNN
  indices once), never through an expanded tensor; a layer over ``[per-pair, per-point]``
  inputs multiplies the per-point part once per point;
- a bias (and a ReLU) after which only a max over neighbours or points is taken is applied to
  the pooled rows: rounding is monotone, so ``max_j (y_j + b) = max_j y_j + b`` exactly;
- the position encoding's last Linear is composed with every fitting layer that reads it, and
  ``r`` rides along the first RPE layer as ``[relu(r), relu(-r)]`` (``r = relu(r) - relu(-r)``
  exactly), so the condition code is never concatenated;
- shapes are static apart from the batch axis.

:func:`export_lean_onnx` traces it with a static batch and wraps the graph in a ``Scan`` over
chunks of patches (:func:`chunked_graph`), so whatever batch the caller sends, each operator
works on one chunk whose activations stay in the CPU caches.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from .config import ModelConfig
from .model import (
    GlobalShiftLayer,
    HSurfNet,
    HyperSurfaceFitting,
    LocalAggregation,
    ResidualBlock,
    _Dense,
)

__all__ = ["LeanHSurfNet", "chunked_graph", "export_lean_onnx", "lean_module", "output_names"]

_F64 = torch.float64


# ---------------------------------------------------------------------------- folding helpers
def _bn_affine(bn: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Eval-mode BatchNorm as ``y = x * scale + shift``; both (C,) float64."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("lean_module needs BatchNorm layers with running statistics")
    scale = torch.rsqrt(bn.running_var.detach().to(_F64) + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.detach().to(_F64)
    shift = -bn.running_mean.detach().to(_F64) * scale
    if bn.bias is not None:
        shift = shift + bn.bias.detach().to(_F64)
    return scale, shift


def _folded(
    weight: Tensor, bias: Tensor | None, bn: nn.BatchNorm1d | None
) -> tuple[Tensor, Tensor]:
    """Linear (weight (out, in), bias (out,)) followed by ``bn``: the equivalent (W, b), float64."""
    w = weight.detach().to(_F64)
    b = torch.zeros(w.shape[0], dtype=_F64) if bias is None else bias.detach().to(_F64)
    if bn is not None:
        scale, shift = _bn_affine(bn)
        w = w * scale[:, None]
        b = b * scale + shift
    return w, b


def _dense_folded(layer: _Dense) -> tuple[Tensor, Tensor]:
    """(W, b) float64 of a ``_Dense`` unit with its BatchNorm folded in."""
    return _folded(layer.linear.weight, layer.linear.bias, layer.bn)


class _Affine(nn.Module):
    """``x @ weight.T + bias`` (optionally ReLU) over 2-D rows; exports as one Gemm.

    Holds ``weight_t`` (in, out) and ``bias`` (out,) float32 buffers.
    """

    def __init__(self, weight: Tensor, bias: Tensor | None, relu: bool) -> None:
        super().__init__()
        f32 = torch.float32
        self.register_buffer("weight_t", weight.detach().to(f32, copy=True).t().contiguous())
        self.register_buffer("bias", None if bias is None else bias.detach().to(f32, copy=True))
        self.relu = relu

    def forward(self, x: Tensor) -> Tensor:
        """x: (rows, in) float32 -> (rows, out)."""
        y = x @ self.weight_t if self.bias is None else torch.addmm(self.bias, x, self.weight_t)
        return nnf.relu(y) if self.relu else y


def _affine(wb: tuple[Tensor, Tensor], relu: bool) -> _Affine:
    """:class:`_Affine` from a folded (W, b) pair."""
    return _Affine(wb[0], wb[1], relu)


# ---------------------------------------------------------------------------- space transformation
class _LeanLocalAggregation(nn.Module):
    """Lean :class:`LocalAggregation`: per-point GEMMs, one g-wide gather, per-edge small GEMMs."""

    def __init__(self, stage: LocalAggregation, n: int, k: int) -> None:
        super().__init__()
        c, g = stage.channels, stage.growth
        self.first = stage.first
        self.k, self.g = k, g
        self.trans = _affine(_dense_folded(stage.trans), relu=True)
        w, b = _dense_folded(stage.layer_first)
        if self.first:
            # BN(W [p_j - p_i, x_j - x_i] + b) = v_j - (v_i - b') with v = W' [p, x].
            self.edge_pos = _Affine(w[:, :3], None, relu=False)
            self.edge_x = _Affine(w[:, 3:], None, relu=False)
            self.register_buffer("first_bias", b.float())
        else:
            wa, wb, wc = w[:, :c], w[:, c : 2 * c], w[:, 2 * c :]
            self.edge_self = _Affine(wa - wc, b, relu=False)
            self.edge_nbr = _Affine(wb + wc, None, relu=False)
        # Later layers: input columns [pair features | x_i]; the x_i part is per point.
        self.pair_parts = nn.ModuleList()
        self.point_parts = nn.ModuleList()
        layers = [*stage.layers_mid, stage.layer_last]
        for layer in layers:
            w, b = _dense_folded(layer)
            npair = w.shape[1] - c
            self.pair_parts.append(_Affine(w[:, :npair], None, relu=False))
            self.point_parts.append(_Affine(w[:, npair:], b, relu=False))

    def _per_point(self, y: Tensor, u: Tensor) -> Tensor:
        """Edge rows y (B*N*k, g) plus a per-point term u (B*N, g) -> (B*N*k, g).

        u is expanded explicitly: ONNX Runtime broadcasts over g-wide spans slowly.
        """
        k, g = self.k, self.g
        y3 = y.view(-1, k, g)
        return (y3 + u.unsqueeze(1).expand_as(y3)).view(-1, g)

    def _max(self, y: Tensor) -> Tensor:
        """Max over the neighbours: (B*N*k, g) -> (B*N, g)."""
        return y.view(-1, self.k, self.g).amax(dim=1)

    def forward(self, x: Tensor, pos: Tensor, nbr: Tensor) -> Tensor:
        """x: (B*N, Cin), pos: (B*N, 3), nbr: (B*N*k,) flat rows -> (B*N, Cout) float32.

        Edge tensors are (B*N*k, g), row (i, j) for the j-th neighbour of point i.
        """
        x = self.trans(x)  # (B*N, c)
        if self.first:
            v = self.edge_pos(pos) + self.edge_x(x)  # (B*N, g)
            pre = self._per_point(v[nbr], self.first_bias - v)
        else:
            pre = self._per_point(self.edge_nbr(x)[nbr], self.edge_self(x))
        feats = [nnf.relu(pre)]  # [f_1] (rows, g)
        pooled = [self._max(feats[0])]
        last = len(self.pair_parts) - 1
        parts = zip(self.pair_parts, self.point_parts, strict=True)
        for i, (pair_part, point_part) in enumerate(parts):
            # Input columns [f_l, ..., f_1]: one product per block of g columns, accumulated.
            y = self._pair_product(pair_part.weight_t, feats)
            if i == last:
                # max_j (y_j + u) = max_j y_j + u exactly: add the per-point term after the max.
                pooled.insert(0, self._max(y) + point_part(x))
            else:
                f = nnf.relu(self._per_point(y, point_part(x)))
                pooled.insert(0, self._max(f))
                feats.insert(0, f)
        return torch.cat([*pooled, x], dim=-1)

    def _pair_product(self, weight_t: Tensor, feats: list[Tensor]) -> Tensor:
        """[f_l, ..., f_1] @ weight_t without the concatenation; feats each (rows, g)."""
        g = self.g
        y = feats[-1] @ weight_t[(len(feats) - 1) * g :]
        for j in range(len(feats) - 2, -1, -1):
            y = torch.addmm(y, feats[j], weight_t[j * g : (j + 1) * g])
        return y


class _LeanShift(nn.Module):
    """Lean :class:`GlobalShiftLayer` on 2-D rows."""

    def __init__(self, layer: GlobalShiftLayer, n_in: int, n_out: int) -> None:
        super().__init__()
        self.n_in, self.n_out = n_in, n_out
        w, b = _dense_folded(layer.conv_in)
        self.conv_in = _Affine(w, None, relu=False)
        self.register_buffer("conv_in_bias", b.float())
        self.fc = _affine(_dense_folded(layer.fc), relu=True)
        w, b = _dense_folded(layer.conv_out)
        ns = layer.global_dim + layer.prev_global
        self.shared_part = _Affine(w[:, :ns], b, relu=False)
        self.point_part = _Affine(w[:, ns:], None, relu=False)
        self.cin = w.shape[1] - ns
        self.cout = w.shape[0]

    def forward(self, x: Tensor, prev: Tensor | None) -> tuple[Tensor, Tensor]:
        """x: (B*N_in, C), prev: (B, C_prev) or None -> ((B*n_out, cout), glob (B, C/2))."""
        # max_j relu(y_j + b) = relu(max_j y_j + b): bias and ReLU on the pooled rows only.
        h = self.conv_in(x)
        pooled = nnf.relu(h.view(-1, self.n_in, h.shape[-1]).amax(dim=1) + self.conv_in_bias)
        glob = self.fc(pooled)  # (B, C/2)
        shared = glob if prev is None else torch.cat([glob, prev], dim=-1)
        xs = x.view(-1, self.n_in, self.cin)[:, : self.n_out].reshape(-1, self.cin)
        y = self.point_part(xs).view(-1, self.n_out, self.cout)
        y = nnf.relu(y + self.shared_part(shared).unsqueeze(1))
        return y.view(-1, self.cout), glob


# ---------------------------------------------------------------------------- surface fitting
class _LeanFitting(nn.Module):
    """RPE + :class:`HyperSurfaceFitting` + max over K on 2-D (pair) rows.

    The pre-activation BatchNorms (``relu(s * z + t)`` before ``conv_1`` of every block and
    before ``conv_out``) need no pass of their own when every scale s is positive:
    ``relu(s z + t) = s relu(z + t / s)``, so s folds into the next Linear's input columns and
    the residual stream carries the offset ``t / s`` (its change from block to block folds into
    the bias that every block adds to the stream anyway). Otherwise scale and shift are applied
    explicitly.
    """

    #: largest offset |t / s| the stream may carry (beyond it, rounding would grow).
    MAX_OFFSET = 1e3

    def __init__(self, model: HSurfNet) -> None:
        super().__init__()
        cfg = model.cfg
        fit: HyperSurfaceFitting = model.fitting
        self.k = cfg.rpe_knn
        self.width = fit.width
        lin1, lin2 = model.rpe[0], model.rpe[2]
        assert isinstance(lin1, nn.Linear) and isinstance(lin2, nn.Linear)
        # First RPE layer, augmented: relu(r @ [W1; I; -I].T + [b1; 0; 0]) = [h, relu(r), relu(-r)].
        w1 = lin1.weight.detach().to(_F64)
        eye = torch.eye(3, dtype=_F64)
        b_aug = torch.cat([lin1.bias.detach().to(_F64), torch.zeros(6, dtype=_F64)])
        self.rpe_in = _Affine(torch.cat([w1, eye, -eye], dim=0), b_aug, relu=True)
        # Layers reading [C, G] (conv_p, every fc_c) with C = [r, W2 h + b2].
        w2, b2 = lin2.weight.detach().to(_F64), lin2.bias.detach().to(_F64)
        readers = [fit.conv_p, *(blk.fc_c for blk in fit.blocks)]
        cp = fit.cond_pair
        pair_w, point_w, point_b = [], [], []
        for lay in readers:
            w, b = lay.weight.detach().to(_F64), lay.bias.detach().to(_F64)
            wr, wq, wg = w[:, :3], w[:, 3:cp], w[:, cp:]
            pair_w.append(torch.cat([wq @ w2, wr, -wr], dim=1))
            point_w.append(wg)
            point_b.append(b + wq @ b2)
        blocks: list[ResidualBlock] = list(fit.blocks)  # type: ignore[arg-type]
        # conv_2's bias folds into the bias of the fc_c added in the same block.
        for i, blk in enumerate(blocks):
            point_b[i + 1] = point_b[i + 1] + blk.conv_2.bias.detach().to(_F64)
        # Pre-activation BatchNorms: bn_1 of each block, then bn_out.
        affines = [_bn_affine(blk.bn_1) for blk in blocks] + [_bn_affine(fit.bn_out)]
        offsets = [shift / scale for scale, shift in affines]
        self.offset_stream = all(
            bool((scale > 0).all()) and bool(off.abs().max() <= self.MAX_OFFSET)
            for (scale, _), off in zip(affines, offsets, strict=True)
        )
        # Input-column scales of conv_1 of each block and of conv_out (offset stream only).
        in_scale: list[Tensor | None] = [None] * (len(blocks) + 1)
        if self.offset_stream:
            # Stream z_i = net_i + offset_i; z_{i+1} - z_i gains offset_{i+1} - offset_i.
            for i, off in enumerate(offsets):
                point_b[i] = point_b[i] + (off - (offsets[i - 1] if i else 0.0))
            in_scale = [scale for scale, _ in affines]
        else:
            for i, (scale, shift) in enumerate(affines):
                self.register_buffer(f"pre_scale_{i}", scale.float())
                self.register_buffer(f"pre_shift_{i}", shift.float())
        self.pair_parts = nn.ModuleList(_Affine(w, None, relu=False) for w in pair_w)
        self.point_all = _Affine(torch.cat(point_w, dim=0), torch.cat(point_b), relu=False)
        self.conv_1 = nn.ModuleList()
        self.conv_2 = nn.ModuleList()
        for i, blk in enumerate(blocks):
            w, b = _folded(blk.conv_1.weight, blk.conv_1.bias, blk.bn_2)
            if in_scale[i] is not None:
                w = w * in_scale[i][None, :]
            self.conv_1.append(_Affine(w, b, relu=True))
            self.conv_2.append(_Affine(blk.conv_2.weight.detach().to(_F64), None, relu=False))
        w = fit.conv_out.weight.detach().to(_F64)
        if in_scale[-1] is not None:
            w = w * in_scale[-1][None, :]
        self.conv_out = _Affine(w, None, relu=False)
        self.register_buffer("conv_out_bias", fit.conv_out.bias.detach().to(_F64).float())
        self.n_blocks = len(blocks)

    def _activate(self, z: Tensor, i: int) -> Tensor:
        """ReLU of pre-activation BatchNorm ``i`` (before its scale when the stream is offset)."""
        if self.offset_stream:
            return nnf.relu(z)
        return nnf.relu(z * getattr(self, f"pre_scale_{i}") + getattr(self, f"pre_shift_{i}"))

    def _per_point(self, y: Tensor, u: Tensor) -> Tensor:
        """Pair rows y (B*M*K, W) plus a per-point term u (B*M, W) -> (B*M*K, W)."""
        k, w = self.k, self.width
        return (y.view(-1, k, w) + u.unsqueeze(1)).view(-1, w)

    def forward(self, rel: Tensor, g: Tensor) -> Tensor:
        """rel: (B*M*K, 3) relative positions, row (i, j) for neighbour j of point i;
        g: (B*M, code) -> (B*M, out) float32."""
        k, w = self.k, self.width
        h = self.rpe_in(rel)  # (rows, rpe_hidden + 6)
        q = self.point_all(g)  # (B*M, (blocks + 1) * W): per-point terms and biases
        z = self._per_point(self.pair_parts[0](h), q[:, :w])
        for i in range(self.n_blocks):
            dx = self.conv_1[i](self._activate(z, i))
            # z + the C part of fc_c as one GEMM accumulating into z; + its per-point part.
            z = torch.addmm(z, h, self.pair_parts[i + 1].weight_t)
            z = self._per_point(z, q[:, (i + 1) * w : (i + 2) * w])
            z = torch.addmm(z, dx, self.conv_2[i].weight_t)  # + conv_2 (bias folded into q)
        out = self.conv_out(self._activate(z, self.n_blocks))
        # max over K, then conv_out's bias (max commutes with adding a constant).
        return out.view(-1, k, out.shape[-1]).amax(dim=1) + self.conv_out_bias


# ---------------------------------------------------------------------------- full model
class LeanHSurfNet(nn.Module):
    """Inference-only HSurf-Net with folded BatchNorms and 2-D GEMM layout (see module doc).

    forward(patches (B, P, 3) float32) -> ``(normal (B, 3), weights (B, M))`` and, with a point
    head, ``point_normals (B, M, 3)``, as :meth:`HSurfNet.forward` in eval mode.
    """

    def __init__(self, model: HSurfNet) -> None:
        super().__init__()
        cfg: ModelConfig = model.cfg
        self.cfg = cfg
        n, m = cfg.patch_size, cfg.num_out
        self.n, self.m = n, m
        self.k_all = max(cfg.knn + 1, cfg.rpe_knn)
        space = model.space
        self.stages = nn.ModuleList(
            _LeanLocalAggregation(s, n, cfg.knn) for s in space.stages  # type: ignore[arg-type]
        )
        self.conv_la = _affine(_dense_folded(space.conv_la), relu=True)
        self.shift_1 = _LeanShift(space.shift_1, n, 2 * m)
        self.shift_2 = _LeanShift(space.shift_2, 2 * m, m)
        self.shift_3 = _LeanShift(space.shift_3, m, m)
        self.code = nn.ModuleList(
            _affine(_dense_folded(d), relu=True) for d in space.code_convs  # type: ignore[arg-type]
        )
        self.fitting = _LeanFitting(model)
        self.out_1 = _affine(_dense_folded(model.out_1), relu=True)
        self.out_w = _affine(_folded(model.out_w.weight, model.out_w.bias, None), relu=False)
        self.out_2 = _affine(_dense_folded(model.out_2), relu=True)
        self.out_n = _affine(_folded(model.out_n.weight, model.out_n.bias, None), relu=False)
        self.point_head = bool(cfg.point_head)
        if self.point_head:
            self.point_1 = _affine(_dense_folded(model.point_1), relu=True)
            self.point_n = _affine(_folded(model.point_n.weight, model.point_n.bias, None), False)
        # Distances are computed against the points in a fixed random column order: ONNX Runtime's
        # TopK keeps a heap over each row, which patches sorted nearest-first (neighbours at
        # nearby indices, approached from far) make it rebuild often. The values are the same;
        # indices are mapped back.
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
        self.register_buffer("col_perm", perm)
        # -1e30 where column j is point i itself, 0 elsewhere: adding it makes each point its own
        # first neighbour (as the reference's mask) and leaves every other distance unchanged.
        self.register_buffer("self_bias", (perm.unsqueeze(0) == torch.arange(n).unsqueeze(1))
                             .float() * -1e30)
        self.eval()

    def knn(self, pos: Tensor) -> Tensor:
        """(B, N, 3) float32 -> (B, N, k_all) int64, self first (as :func:`knn_indices`)."""
        with torch.autocast(device_type=pos.device.type, enabled=False):
            pos = pos.float()
            sq = (pos * pos).sum(dim=-1)  # (B, N)
            cols = pos[:, self.col_perm]  # (B, N, 3)
            # (-2 p_i) . p_j is exactly -2 (p_i . p_j): same values as the reference formula.
            d2 = (sq.unsqueeze(2) + sq[:, self.col_perm].unsqueeze(1)) + torch.bmm(
                pos * -2.0, cols.transpose(1, 2))
            d2 = d2 + self.self_bias  # (B, N, N), columns permuted
            idx = torch.topk(d2, self.k_all, dim=2, largest=False, sorted=True).indices
            return self.col_perm[idx]

    def forward(self, patches: Tensor) -> tuple[Tensor, ...]:
        cfg = self.cfg
        n, m = self.n, self.m
        if patches.dim() != 3 or patches.shape[1] != n or patches.shape[2] != 3:
            raise ValueError(f"patches must have shape (B, {n}, 3), got {tuple(patches.shape)}")
        idx = self.knn(patches)  # (B, N, k_all)
        offsets = torch.arange(patches.shape[0], device=patches.device).view(-1, 1, 1) * n
        flat = idx + offsets  # rows of the (B*N, C) feature tables
        nbr = flat[:, :, 1 : cfg.knn + 1].reshape(-1)  # (B*N*knn,)
        pos = patches.reshape(-1, 3)  # (B*N, 3)

        x = pos
        for stage in self.stages:
            x = stage(x, pos, nbr)
        x = self.conv_la(x)
        x, g1 = self.shift_1(x, None)
        x, _ = self.shift_2(x, g1)
        x, _ = self.shift_3(x, None)
        for conv in self.code:
            x = conv(x)  # (B*M, code)

        kr = cfg.rpe_knn
        rows = flat[:, :m, :kr].reshape(-1)  # (B*M*K,)
        centre = patches[:, :m].reshape(-1, 1, 3)
        rel = (pos[rows].view(-1, kr, 3) - centre).view(-1, 3)
        feat = self.out_1(self.fitting(rel, x))  # (B*M, C)
        weights = 0.01 + torch.sigmoid(self.out_w(feat))  # (B*M, 1)
        c = feat.shape[-1]
        pooled = self.out_2(feat * weights).view(-1, m, c).amax(dim=1)  # (B, C)
        normal = nnf.normalize(self.out_n(pooled), p=2.0, dim=-1)
        weights = weights.view(-1, m)
        if not self.point_head:
            return normal, weights
        point = nnf.normalize(self.point_n(self.point_1(feat)), p=2.0, dim=-1)
        return normal, weights, point.view(-1, m, 3)


def lean_module(model: HSurfNet) -> LeanHSurfNet:
    """Inference-only module with ``model``'s weights (copied, folded) and the same outputs.

    The lean module is independent of ``model`` afterwards (its buffers are float32 copies).
    """
    with torch.no_grad():
        return LeanHSurfNet(model).eval()


# ---------------------------------------------------------------------------- ONNX export
def output_names(cfg: ModelConfig) -> list[str]:
    """The model contract's output names for ``cfg``."""
    return ["normals", "weights"] + (["point_normals"] if cfg.point_head else [])


def export_lean_onnx(model: HSurfNet, chunk: int = 1, wrap: bool = True) -> Any:
    """``onnx.ModelProto`` (opset 17, no metadata) of ``lean_module(model)``.

    chunk >= 1: the graph is traced with a static batch of ``chunk`` patches and wrapped by
    :func:`chunked_graph` (dynamic batch outside, ``chunk`` patches per operator inside);
    ``wrap=False`` returns the static-batch graph itself. chunk = 0: one graph over the whole
    dynamic batch.
    """
    import io
    import warnings

    import onnx

    if chunk < 0:
        raise ValueError(f"chunk must be >= 0, got {chunk}")
    cfg = model.cfg
    lean = lean_module(model)
    names = output_names(cfg)
    example = torch.zeros(chunk or 2, cfg.patch_size, 3)
    example[:, 1:] = torch.linspace(-0.5, 0.5, 3 * (cfg.patch_size - 1)).view(-1, 3)
    dynamic = None if chunk else {n: {0: "batch"} for n in ["patches", *names]}
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(lean, (example,), buffer, input_names=["patches"], output_names=names,
                          dynamic_axes=dynamic, opset_version=17, dynamo=False)
    proto = onnx.load_from_string(buffer.getvalue())
    return chunked_graph(proto, chunk) if chunk and wrap else proto


def chunked_graph(inner: Any, chunk: int) -> Any:
    """Wrap an exported model with a static batch of ``chunk`` into a dynamic-batch model.

    ``inner``: an ``onnx.ModelProto`` with input ``patches`` (chunk, P, 3) and outputs of shape
    (chunk, ...). The result has input ``patches`` (batch, P, 3) and the same outputs with a
    dynamic batch: a ``Scan`` runs ``inner`` on consecutive chunks (the last one zero-padded),
    so every operator works on ``chunk`` patches whatever the caller's batch size, and the
    activations of a chunk stay in the CPU caches.
    """
    import onnx
    from onnx import TensorProto, helper

    graph = inner.graph
    (inp,) = graph.input
    patch_size = inp.type.tensor_type.shape.dim[1].dim_value
    prefix = "chunk/"
    body = onnx.GraphProto()
    body.CopyFrom(graph)
    body.name = "chunk_body"
    renames = {inp.name: prefix + inp.name, **{o.name: prefix + o.name for o in graph.output}}
    for node in body.node:
        node.input[:] = [renames.get(name, name) for name in node.input]
        node.output[:] = [renames.get(name, name) for name in node.output]
    for value in [*body.input, *body.output]:
        value.name = renames[value.name]

    def const(name: str, values: list[int]) -> Any:
        return helper.make_tensor(name, TensorProto.INT64, [len(values)], values)

    outer_nodes = [helper.make_node("Shape", ["patches"], ["n"], start=0, end=1)]
    padded = "patches"
    if chunk > 1:
        # Zero patches up to a multiple of chunk (their results are sliced off).
        padded = "padded"
        outer_nodes += [
            helper.make_node("Mod", ["n", "chunk"], ["rem"]),
            helper.make_node("Sub", ["chunk", "rem"], ["gap"]),
            helper.make_node("Mod", ["gap", "chunk"], ["pad"]),
            helper.make_node("Concat", ["pad", "point_dims"], ["pad_shape"], axis=0),
            helper.make_node("ConstantOfShape", ["pad_shape"], ["zeros"],
                             value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
            helper.make_node("Concat", ["patches", "zeros"], [padded], axis=0),
        ]
    outer_nodes += [
        helper.make_node("Reshape", [padded, "chunk_shape"], ["chunks"]),
        helper.make_node("Scan", ["chunks"], [f"scan/{o.name}" for o in graph.output],
                         body=body, num_scan_inputs=1),
    ]
    outputs = []
    for out in graph.output:
        dims = [d.dim_value for d in out.type.tensor_type.shape.dim][1:]
        outer_nodes += [
            helper.make_node("Reshape", [f"scan/{out.name}", f"shape/{out.name}"],
                             [f"flat/{out.name}"]),
            helper.make_node("Slice", [f"flat/{out.name}", "start", "n"], [out.name]),
        ]
        outputs.append(helper.make_tensor_value_info(
            out.name, out.type.tensor_type.elem_type, ["batch", *dims]))
    inits = [
        *([const("chunk", [chunk]), const("point_dims", [patch_size, 3])] if chunk > 1 else []),
        const("chunk_shape", [-1, chunk, patch_size, 3]),
        const("start", [0]),
        *(const(f"shape/{o.name}", [-1, *[d.dim_value for d in o.type.tensor_type.shape.dim][1:]])
          for o in graph.output),
    ]
    outer = helper.make_graph(
        outer_nodes, graph.name or "hsurf",
        [helper.make_tensor_value_info("patches", TensorProto.FLOAT, ["batch", patch_size, 3])],
        outputs, inits,
    )
    model = helper.make_model(outer, opset_imports=list(inner.opset_import))
    model.ir_version = inner.ir_version
    return model
