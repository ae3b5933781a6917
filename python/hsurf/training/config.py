"""Model configuration for HSurf-Net.

The defaults reproduce the published network (NeurIPS 2022): patch of 700 points, 16 nearest
neighbours for local aggregation and for the relative position encoding; 2,155,712 trainable
parameters.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

#: Which weights of a checkpoint to export: the run's average when it has one ("auto"), the
#: last step's ("latest") or the average ("average"); see ``train.model_from_checkpoint``.
WEIGHT_CHOICES = ("auto", "latest", "average")

__all__ = ["ModelConfig"]


def _as_int_tuple(value: Any, name: str) -> tuple[int, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be a sequence of ints, got {value!r}")
    items = tuple(value)
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name} must contain ints only, got {value!r}")
    return items


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of one HSurf-Net variant (defaults = published configuration).

    Scales: the Space Transformation works on the first ``patch_size`` points, then
    ``patch_size // 2``, then ``num_out = patch_size // 4`` twice; the hyper surface fitting
    and the output module work on the ``num_out`` points nearest the query.
    """

    #: N, points per patch (query first, sorted nearest first).
    patch_size: int = 700
    #: neighbours of every patch point (self excluded) for the local aggregation layers.
    knn: int = 16
    #: K of the relative position encoding (self included, first).
    rpe_knn: int = 16
    #: number of local aggregation stages.
    la_stages: int = 4
    #: per-point width each stage maps its input to before the dense block.
    la_channels: int = 24
    #: layers of each dense block (first, ``la_layers - 2`` middle ones, last).
    la_layers: int = 3
    #: growth rate (output width) of every dense-block layer.
    la_growth: int = 12
    #: width of the 1x1 conv after the local aggregation (input of the global shift layers).
    la_out_channels: int = 128
    #: output widths of the three global shift layers (scales N -> N/2 -> N/4 -> N/4).
    shift_channels: tuple[int, ...] = field(default=(256, 512, 512))
    #: widths of the 1x1 convs after the shift layers; the last one is the size of G.
    code_channels: tuple[int, ...] = field(default=(256, 128))
    #: hidden and output width of the position-encoding MLP (3 -> hidden -> out).
    rpe_hidden: int = 64
    rpe_channels: int = 64
    #: width of the hyper surface fitting module.
    fit_channels: int = 128
    #: number of conditioned residual blocks in the hyper surface fitting module.
    fit_blocks: int = 3
    #: width of the output module convs.
    out_channels: int = 128
    #: 1 adds a head predicting the normals of all M nearest points of the patch (the
    #: patch-to-patch "fast" mode); 0 (published) predicts the query's normal only.
    point_head: int = 0

    def __post_init__(self) -> None:
        # Normalise sequences to tuples (keeps the dataclass hashable and JSON round trips exact).
        for name in ("shift_channels", "code_channels"):
            object.__setattr__(self, name, _as_int_tuple(getattr(self, name), name))
        self.validate()

    # ------------------------------------------------------------------ derived sizes
    @property
    def num_out(self) -> int:
        """M = N // 4: points that get a location code and a weight."""
        return self.patch_size // 4

    @property
    def la_stage_channels(self) -> int:
        """Output width of one local aggregation stage (24 + 3 * 12 = 60 by default)."""
        return self.la_channels + self.la_layers * self.la_growth

    @property
    def code_dim(self) -> int:
        """Width of the global location code G."""
        return self.code_channels[-1]

    @property
    def condition_dim(self) -> int:
        """Width of the condition code C per (point, neighbour) pair: r plus MLP(r)."""
        return 3 + self.rpe_channels

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Raise ``ValueError`` with a readable message for an inconsistent configuration."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"{f.name} must be an int, got {v!r}")
                if v < (0 if f.name == "point_head" else 1):
                    raise ValueError(f"{f.name} must be >= 1, got {value!r}")
        if self.point_head not in (0, 1):
            raise ValueError(f"point_head must be 0 or 1, got {self.point_head}")
        if self.patch_size % 4 != 0:
            raise ValueError(f"patch_size must be divisible by 4, got {self.patch_size}")
        if self.patch_size < 4 * self.knn:
            raise ValueError(
                f"patch_size must be >= 4 * knn = {4 * self.knn}, got {self.patch_size}"
            )
        if self.rpe_knn > self.patch_size:
            raise ValueError(
                f"rpe_knn ({self.rpe_knn}) must not exceed patch_size ({self.patch_size})"
            )
        if self.la_layers < 2:
            raise ValueError(f"la_layers must be >= 2 (first and last layer), got {self.la_layers}")
        if len(self.shift_channels) != 3:
            raise ValueError(
                "shift_channels must have exactly 3 entries (scales N -> N/2 -> N/4 -> N/4), "
                f"got {self.shift_channels}"
            )
        if not self.code_channels:
            raise ValueError("code_channels must have at least one entry")
        # Each shift layer's FC halves its input width; the halves must not vanish.
        widths = (self.la_out_channels, *self.shift_channels[:-1])
        for w in widths:
            if w < 2:
                raise ValueError(f"shift layer input widths must be >= 2, got {widths}")

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; missing keys take defaults, unknown keys are an error."""
        if not isinstance(data, dict):
            raise ValueError(f"ModelConfig.from_dict expects a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {unknown}")
        return cls(**data)
