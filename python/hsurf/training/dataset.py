"""Training and validation patches, made by the engine's own patch function.

A pool of point clouds with exact normals (synthetic shapes, PCPNet-format shapes, mesh samples,
each with a random PCPNet-style corruption) is kept in memory with their KD-trees; batches draw
query points from several pool members at once, and pool members are replaced as training
goes. Patches come from :meth:`hsurf.Cloud.patches`, so the frames are exactly those of
inference; ground-truth normals are rotated into the patch frame (``n_local = n_world @ R``).

Real shapes come from ``data_dir``: by default every PCPNet shape in ``pcpnet_format/`` but the
validation shape(s) and their variants, and every mesh file in ``meshes/``. All of them are
read before training starts; a broken one is an InputError naming its file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cloud import Cloud
from ..errors import InputError, MissingDependencyError, first_line
from .data.corruption import corrupt_sample
from .data.mesh_sampling import sample_mesh_file
from .data.pcpnet import PcpnetFormatError, read_shape
from .data.shapes import random_shape
from .data.surface_sample import SurfaceSample, unit_vectors

#: Validation variants: name -> (noise fraction of the bbox diagonal, density variant).
VARIANTS: dict[str, tuple[float, str]] = {
    "clean": (0.0, "uniform"),
    "noise_0.12%": (0.0012, "uniform"),
    "noise_0.6%": (0.006, "uniform"),
    "noise_1.2%": (0.012, "uniform"),
    "gradient": (0.0, "gradient"),
    "striped": (0.0, "striped"),
}


@dataclass(frozen=True)
class DataConfig:
    """What the training stream and the validation split are made of."""

    data_dir: str | None = None  #: folder with pcpnet_format/ and meshes/ (../shared/data)
    #: PCPNet shapes to train on; None: all in pcpnet_format/ but the validation ones
    train_pcpnet: tuple[str, ...] | None = None
    #: mesh files to train on; None: all in meshes/ (see MESH_SUFFIXES)
    train_meshes: tuple[str, ...] | None = None
    val_pcpnet: tuple[str, ...] = ("151A_100k_0",)  #: held out: never used for training
    points_per_shape: int = 100_000
    real_fraction: float = 0.25  #: share of pool members made from real shapes
    pool_size: int = 16
    refresh_every: int = 20  #: steps between replacing one pool member
    shapes_per_batch: int = 4
    noise_levels: tuple[float, ...] = (0.0, 0.0012, 0.006, 0.012)
    density_weights: tuple[float, float, float] = (0.7, 0.15, 0.15)  #: uniform/gradient/striped
    val_synthetic_shapes: int = 6
    val_queries: int = 100  #: per shape and variant
    val_seed: int = 20221128

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> DataConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in known}
        return cls(**values)


@dataclass
class PoolMember:
    label: str
    cloud: Cloud
    normals: np.ndarray  #: (N, 3) float32 exact unit normals


def patch_batch(
    member: PoolMember, queries: np.ndarray, patch_size: int, point_normals: int = 0
) -> tuple[np.ndarray, ...]:
    """Patches (B, P, 3) float32 and ground-truth normals in the patch frame (B, 3) float32.

    With `point_normals` = M > 0 also the patch-frame normals (B, M, 3) of the M nearest
    points of each patch (patch rows 0..M-1).
    """
    if not point_normals:
        patches, rotations, _ = member.cloud.patches(queries, patch_size)
        local = np.einsum("bi,bik->bk", member.normals[queries], rotations)
        return patches, local.astype(np.float32)
    patches, rotations, _, nbr = member.cloud.patches(queries, patch_size, return_neighbors=True)
    local = np.einsum("bi,bik->bk", member.normals[queries], rotations)
    near = np.einsum("bmi,bik->bmk", member.normals[nbr[:, :point_normals]], rotations)
    return patches, local.astype(np.float32), near.astype(np.float32)


#: Suffixes of the mesh files read from ``meshes/`` (any format trimesh reads by them).
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off")
#: A real shape needs this many times the patch size in points: the density variants keep
#: about half of a cloud, and every variant must still fill a patch.
POINTS_PER_PATCH_POINT = 4


def is_held_out(name: str, config: DataConfig) -> bool:
    """Whether PCPNet shape `name` belongs to the validation split: a `val_pcpnet` name or a
    variant of one (a name that begins with it, e.g. ``151A_100k_0005``)."""
    return any(name.startswith(held) for held in config.val_pcpnet)


def pcpnet_shape_names(folder: Path) -> list[str]:
    """The sorted names of the shapes in a ``pcpnet_format/`` folder (stems of its ``.xyz`` and
    ``.normals`` entries; a shape that lacks one of them is refused when it is read)."""
    if not folder.is_dir():
        return []
    return sorted({entry.stem for entry in folder.iterdir()
                   if entry.suffix in (".xyz", ".normals") and not entry.name.startswith(".")})


def mesh_file_names(folder: Path) -> list[str]:
    """The sorted names of the mesh files (:data:`MESH_SUFFIXES`) in a ``meshes/`` folder."""
    if not folder.is_dir():
        return []
    return sorted(entry.name for entry in folder.iterdir()
                  if entry.suffix.lower() in MESH_SUFFIXES and not entry.name.startswith("."))


def training_shape_names(config: DataConfig) -> tuple[list[str], list[str]]:
    """(PCPNet shape names, mesh file names) the training stream reads from `data_dir`.

    `train_pcpnet` / `train_meshes` of None stand for every shape in ``pcpnet_format/`` but
    the held-out ones (:func:`is_held_out`) and every mesh file in ``meshes/``. Raises
    InputError for a named training shape that is held out, or a `data_dir` without any.
    """
    if not config.data_dir:
        return [], []
    root = Path(config.data_dir)
    if config.train_pcpnet is None:
        pcpnet = [name for name in pcpnet_shape_names(root / "pcpnet_format")
                  if not is_held_out(name, config)]
    else:
        pcpnet = list(config.train_pcpnet)
        leaked = [name for name in pcpnet if is_held_out(name, config)]
        if leaked:
            raise InputError(f"{root / 'pcpnet_format'}: {', '.join(leaked)} is held out for "
                             "validation and cannot also be a training shape")
    meshes = (mesh_file_names(root / "meshes") if config.train_meshes is None
              else list(config.train_meshes))
    if not pcpnet and not meshes:
        held = ", ".join(config.val_pcpnet) or "none"
        raise InputError(f"{root} holds no training shape: pcpnet_format/ needs <name>.xyz with "
                         f"<name>.normals (besides the validation shape(s): {held}), meshes/ "
                         f"a {'/'.join(MESH_SUFFIXES)} file")
    return pcpnet, meshes


def validation_shape_names(config: DataConfig) -> list[str]:
    """The `val_pcpnet` shapes present in ``data_dir/pcpnet_format`` (a shape with neither file
    there is left out: the validation split is then synthetic shapes only)."""
    if not config.data_dir:
        return []
    folder = Path(config.data_dir) / "pcpnet_format"
    return [name for name in config.val_pcpnet
            if (folder / f"{name}.xyz").exists() or (folder / f"{name}.normals").exists()]


def read_pcpnet_sample(folder: Path, name: str, min_points: int = 0,
                       purpose: str = "a training shape") -> SurfaceSample:
    """PCPNet shape `name` of `folder` with unit normals; InputError naming the file for a
    missing, malformed or non-finite file, a zero normal or fewer than `min_points` points
    (the message says `purpose` needs them)."""
    try:
        shape = read_shape(folder, name)
    except (OSError, PcpnetFormatError) as exc:
        raise InputError(str(exc)) from None
    if len(shape) < min_points:
        raise InputError(f"{folder / name}.xyz: {len(shape)} points; {purpose} needs at least "
                         f"{min_points}")
    return SurfaceSample(shape.points, unit_vectors(shape.normals), "pcpnet")


def sample_mesh_sample(path: Path, rng: np.random.Generator, points: int) -> SurfaceSample:
    """`points` samples of the mesh file `path`; an error naming the file for a missing or
    unreadable mesh, one without a usable triangle, or a missing trimesh."""
    try:
        return sample_mesh_file(rng, path, points)
    except MissingDependencyError as exc:
        raise MissingDependencyError(f"{path}: {exc}") from None
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a mesh file") from None
    except Exception as exc:  # trimesh's parsers raise many kinds on a broken file
        text = first_line(exc).removeprefix(f"{path}: ")
        raise InputError(f"{path}: not a usable mesh ({text})") from None


def _load_real(config: DataConfig, names: list[str], meshes: list[str],
               rng: np.random.Generator, min_points: int) -> list[tuple[str, SurfaceSample]]:
    if not config.data_dir:
        return []
    root = Path(config.data_dir)
    purpose = f"a training shape ({POINTS_PER_PATCH_POINT} x the patch size)"
    out = [(name, read_pcpnet_sample(root / "pcpnet_format", name, min_points, purpose))
           for name in names]
    for mesh in meshes:
        out.append((mesh, sample_mesh_sample(root / "meshes" / mesh, rng,
                                             max(config.points_per_shape, min_points))))
    return out


class TrainingStream:
    """Endless batches of training patches."""

    def __init__(self, config: DataConfig, patch_size: int, rng: np.random.Generator,
                 threads: int = 1, point_normals: int = 0) -> None:
        self.config = config
        self.patch_size = patch_size
        self.point_normals = point_normals
        self.rng = rng
        self.threads = threads
        pcpnet, meshes = training_shape_names(config)
        self.real = _load_real(config, pcpnet, meshes, rng,
                               POINTS_PER_PATCH_POINT * patch_size)
        self.pool: list[PoolMember] = [self._new_member() for _ in range(config.pool_size)]
        self.steps = 0

    def describe(self) -> dict:
        return {
            "real_shapes": [name for name, _ in self.real],
            "validation_shapes": validation_shape_names(self.config),
            "synthetic": "hsurf.training.data.shapes.random_shape (all kinds)",
            "corruption": {"noise_levels": list(self.config.noise_levels),
                           "density_weights": list(self.config.density_weights)},
        }

    def _new_member(self) -> PoolMember:
        c = self.config
        if self.real and self.rng.random() < c.real_fraction:
            name, base = self.real[int(self.rng.integers(len(self.real)))]
        else:
            base = random_shape(self.rng, c.points_per_shape)
            name = f"synthetic:{base.kind}"
        noise = float(self.rng.choice(c.noise_levels))
        weights = np.asarray(c.density_weights, dtype=np.float64)
        density = str(self.rng.choice(["uniform", "gradient", "striped"],
                                      p=weights / weights.sum()))
        sample, _ = corrupt_sample(self.rng, base, noise, density)  # type: ignore[arg-type]
        if len(sample) < self.patch_size * 2:  # heavy density loss on a small shape
            sample, _ = corrupt_sample(self.rng, base, noise, "uniform")
        return PoolMember(f"{name}/{noise:g}/{density}", Cloud(sample.points, threads=self.threads),
                          sample.normals)

    def next_batch(self, batch_size: int) -> tuple[np.ndarray, ...]:
        """Patches (B, P, 3) and patch-frame normals (B, 3), float32 (and (B, M, 3) point
        normals when the stream was made with `point_normals` = M)."""
        self.steps += 1
        if self.steps % self.config.refresh_every == 0:
            self.pool[int(self.rng.integers(len(self.pool)))] = self._new_member()
        groups = min(self.config.shapes_per_batch, batch_size)
        members = self.rng.choice(len(self.pool), groups, replace=groups > len(self.pool))
        sizes = np.full(groups, batch_size // groups)
        sizes[: batch_size % groups] += 1
        parts: list[tuple[np.ndarray, ...]] = []
        for member_index, size in zip(members, sizes, strict=True):
            member = self.pool[int(member_index)]
            queries = self.rng.choice(len(member.cloud), int(size), replace=False)
            parts.append(patch_batch(member, queries, self.patch_size, self.point_normals))
        return tuple(np.concatenate(items) for items in zip(*parts, strict=True))


@dataclass
class ValidationSet:
    """Fixed patches per variant: name -> (patches (M, P, 3), normals (M, 3) patch frame)."""

    variants: dict[str, tuple[np.ndarray, np.ndarray]]
    shapes: list[str]
    #: variant -> (M', M, 3) patch-frame normals of each patch's M nearest points (or empty)
    point_normals: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


@dataclass
class ValidationCloud:
    """One held-out shape under one variant, with its query points."""

    shape: str
    variant: str
    points: np.ndarray  #: (N, 3) float64
    normals: np.ndarray  #: (N, 3) float32 exact normals
    queries: np.ndarray  #: (Q,) int64 query indices


def check_validation_shapes(config: DataConfig, patch_size: int) -> None:
    """Reads the real shapes of the validation split, so that a broken one is refused (an
    InputError naming its file) before training, not at the first validation."""
    _load_real(config, validation_shape_names(config), [], np.random.default_rng(0),
               POINTS_PER_PATCH_POINT * patch_size)


def validation_clouds(config: DataConfig, patch_size: int = 0) -> list[ValidationCloud]:
    """The held-out split: seeded synthetic shapes and the `val_pcpnet` shapes present (see
    :func:`validation_shape_names`), under every variant. With `patch_size`, a real shape of
    fewer than :data:`POINTS_PER_PATCH_POINT` x `patch_size` points is refused.

    Deterministic for a given config (its `val_seed`); training never draws from it.
    """
    rng = np.random.default_rng(config.val_seed)
    bases = _load_real(config, validation_shape_names(config), [], rng,
                       POINTS_PER_PATCH_POINT * patch_size)
    for _ in range(config.val_synthetic_shapes):
        sample = random_shape(rng, config.points_per_shape)
        bases.append((f"synthetic:{sample.kind}", sample))
    out = []
    for shape, base in bases:
        for name, (noise, density) in VARIANTS.items():
            sample, _ = corrupt_sample(rng, base, noise, density)  # type: ignore[arg-type]
            count = min(config.val_queries, len(sample))
            queries = rng.choice(len(sample), count, replace=False)
            out.append(ValidationCloud(shape, name, sample.points, sample.normals,
                                       queries.astype(np.int64)))
    return out


#: Seed of the tuning split (:func:`tuning_clouds`).
TUNING_SEED = 777


def tuning_clouds(config: DataConfig, shapes: int = 4) -> list[ValidationCloud]:
    """A split for choosing inference settings (fast mode's smoothing, ...) without looking at
    the validation split: `shapes` synthetic shapes from seed :data:`TUNING_SEED`, no PCPNet
    shape, under every variant, `val_queries` queries each. Like the validation shapes, they
    are generated from a seed of their own, which the training stream never uses."""
    return validation_clouds(dataclasses.replace(
        config, val_seed=TUNING_SEED, val_pcpnet=(), val_synthetic_shapes=shapes))


def build_validation_set(config: DataConfig, patch_size: int,
                         point_normals: int = 0) -> ValidationSet:
    """Patches of :func:`validation_clouds`, grouped by variant.

    The patches do not depend on `point_normals` (which only adds the M nearest points'
    ground truth), so runs with and without a point head validate on the same set.
    """
    variants: dict[str, tuple[list, list, list]] = {name: ([], [], []) for name in VARIANTS}
    shapes: list[str] = []
    for item in validation_clouds(config, patch_size):
        if item.shape not in shapes:
            shapes.append(item.shape)
        member = PoolMember(item.variant, Cloud(item.points), item.normals)
        # Three stores, two parts without a point head: its targets' store stays empty.
        parts = patch_batch(member, item.queries, patch_size, point_normals)
        for store, part in zip(variants[item.variant], parts, strict=False):
            store.append(part)
    return ValidationSet(
        {k: (np.concatenate(p), np.concatenate(n)) for k, (p, n, _) in variants.items()},
        shapes,
        {k: np.concatenate(m) for k, (_, _, m) in variants.items() if m},
    )
