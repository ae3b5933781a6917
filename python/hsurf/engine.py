"""Engine: learned normals for point clouds through an hsurf ONNX model."""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import _engine
from ._runtime import ensure_runtime
from ._validation import MODES as MODES  # re-exported: hsurf.engine.MODES
from ._validation import (
    as_indices,
    as_points,
    check_memory_budget,
    check_mode,
    check_threads,
    is_int,
    is_real,
)
from .cloud import Cloud
from .errors import InputError, ModelError
from .models import default_model_path

#: Default memory budget of one network batch (patches plus activations), in MiB.
DEFAULT_MEMORY_BUDGET_MB = 1024

#: Default patches covering each point in fast mode (see :class:`Engine`).
DEFAULT_FAST_COVERAGE = 2

#: Default neighbours of fast mode's bilateral smoothing (see :class:`Engine`); 0 turns it off.
DEFAULT_FAST_SMOOTHING = 128

#: Largest fast_smoothing accepted.
MAX_FAST_SMOOTHING = 1024

#: Default smallest k of fast mode's adaptive smoothing (see :class:`Engine`); 0: a fixed k.
DEFAULT_FAST_SMOOTHING_MIN = 16

#: Angle scale of fast mode's smoothing, in units of 1 - |cos| (cpp/include/hsurf/smoothing.hpp).
SMOOTHING_ANGLE_SCALE = 0.1

#: How the smoothing combines the neighbours' normals (cpp/include/hsurf/smoothing.hpp): a
#: weighted linear fit of the normal field in the tangent plane, or a weighted mean.
SMOOTHING_FITS = ("linear", "constant")

#: Fast mode's default smoothing fit (see :class:`Engine`).
DEFAULT_FAST_SMOOTHING_FIT = "linear"


def check_smoothing_fit(value: object, name: str) -> str:
    """`value` if it is one of :data:`SMOOTHING_FITS`, else InputError naming `name`."""
    if not isinstance(value, str) or value not in SMOOTHING_FITS:
        raise InputError(f"{name} must be one of {', '.join(SMOOTHING_FITS)}, not {value!r}")
    return str(value)

#: Largest batch_size accepted (the native engine's own bound).
_MAX_BATCH = 2**20


def _neighbour_count(value: object, name: str) -> int:
    """`value` as an int if it is an integer in [0, MAX_FAST_SMOOTHING], else InputError."""
    if not is_int(value) or not 0 <= value <= MAX_FAST_SMOOTHING:
        raise InputError(f"{name} must be an integer in [0, {MAX_FAST_SMOOTHING}], not "
                         f"{value!r}")
    return int(value)


def _check_model_file(path: Path) -> None:
    """ModelError unless `path` is a regular file, naming what stands there instead."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ModelError(f"model file not found: {path}") from None
    except OSError as exc:
        raise ModelError(f"model file {path}: {exc.strerror}") from None
    if stat.S_ISDIR(mode):
        raise ModelError(f"model path {path} is a folder, not an ONNX file")
    if not stat.S_ISREG(mode):
        raise ModelError(f"model path {path} is not a regular file (a device or pipe?)")


class Engine:
    """Runs an hsurf model (ONNX, model contract version 1) over point clouds.

    Args:
        model: path of an ``.onnx`` file, its bytes, or None for the model shipped with hsurf.
        threads: CPU threads for patch extraction and for ONNX Runtime (default: all CPUs).
        device: ``"cpu"`` or ``"cuda"`` (needs ``onnxruntime-gpu``).
        batch_size: patches per network call, 1 to 1,048,576; None chooses it from
            `memory_budget_mb`.
        memory_budget_mb: memory allowed for one batch of patches and network activations.
        mode: ``"per-point"`` (one patch per point, the published method), ``"fast"``
            (patch-to-patch: each patch predicts the normals of its M nearest points; needs a
            model with a point head, see :attr:`has_fast_mode`), or ``"auto"`` (the default:
            fast when the model has a point head, else per-point; with the shipped model fast
            mode is both faster and more accurate, see its model card).
        fast_coverage: in fast mode, the minimum number of patches covering each point
            (1 <= fast_coverage <= M); None: :data:`DEFAULT_FAST_COVERAGE`, or M if the
            model's point head is smaller.
        fast_reach: in fast mode, the share (0, 1] of the M nearest points of a patch it
            predicts for.
        fast_smoothing: in fast mode, k for the bilateral smoothing of the merged normals:
            each is re-estimated from its k nearest points' normals, the weights falling with
            distance and with the angle between the normals, so that edges stay sharp.
            0 (or 1) turns it off. With `indices`, their k nearest points are estimated too.
        fast_smoothing_fit: "linear" (default): the smoothed normal is that of a weighted
            linear fit of the neighbours' normals in the point's tangent plane, which stays
            unbiased on a curved surface where the neighbours lie mostly on one side (density
            changes, borders); "constant": their weighted mean.
        fast_smoothing_min: k_min > 1 (default :data:`DEFAULT_FAST_SMOOTHING_MIN`, 16): each
            point's k is chosen between k_min and `fast_smoothing` from its local noise
            (:func:`hsurf.local_noise`): k_min where the points lie on a smooth surface, so
            fine detail is kept, `fast_smoothing` where they scatter, so noise is averaged out
            (cpp/include/hsurf/smoothing.hpp). 0, 1 or a value >= `fast_smoothing`: every
            point is smoothed over `fast_smoothing` neighbours (a fixed k).
        fast_seed_share: 0 (default), or a share s in (0, 1]: in fast mode each estimated
            point also gets its own patch's seed-head normal (per-point mode's), and the
            result is the unit vector along (1 - s) fast + s seed. The two heads err
            differently, so a blend is more accurate than either, at the cost of one more
            patch per estimated point (on a whole cloud, per-point mode's speed): meant for
            `indices` that are a small part of the cloud, as in an evaluation on query
            points. On the query points of 48 tuning clouds (`bench/seed_blend.py --shapes
            8`, smoothing then with a fixed k = 128) s = 0.25 gave 5.61 degrees against 5.69
            for fast mode alone and 6.08 for per-point mode.

    Raises:
        InputError: an option out of range (threads in [1, 1024], positive batch size and
            budget, ...).
        ModelError: the model is missing or breaks the contract.

    An Engine may be shared by several Python threads; calls run concurrently and
    independently.
    """

    def __init__(
        self,
        model: str | os.PathLike[str] | bytes | None = None,
        threads: int | None = None,
        device: str = "cpu",
        batch_size: int | None = None,
        memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
        mode: str = "auto",
        fast_coverage: int | None = None,
        fast_reach: float = 1.0,
        fast_smoothing: int = DEFAULT_FAST_SMOOTHING,
        fast_smoothing_fit: str = DEFAULT_FAST_SMOOTHING_FIT,
        fast_smoothing_min: int = DEFAULT_FAST_SMOOTHING_MIN,
        fast_seed_share: float = 0.0,
    ) -> None:
        self.threads = check_threads(threads)
        check_mode(mode)
        self.fast_coverage = DEFAULT_FAST_COVERAGE if fast_coverage is None else fast_coverage
        self.fast_reach = fast_reach
        self.fast_smoothing = fast_smoothing
        self.fast_smoothing_fit = fast_smoothing_fit
        self.fast_smoothing_min = fast_smoothing_min
        self.fast_seed_share = fast_seed_share
        if device not in ("cpu", "cuda"):
            raise InputError(f"device must be 'cpu' or 'cuda', not {device!r}")
        if batch_size is not None and (
            not is_int(batch_size)
            or not 1 <= batch_size <= _MAX_BATCH
        ):
            raise InputError(f"batch_size must be a positive integer (at most {_MAX_BATCH}) or "
                             f"None, not {batch_size!r}")
        check_memory_budget(memory_budget_mb)
        ensure_runtime()
        if model is None:
            model = default_model_path()
        if isinstance(model, (bytes, bytearray, memoryview)):
            self.model_path: Path | None = None
            native = _engine.Model.from_bytes(bytes(model), threads=self.threads, device=device)
        elif isinstance(model, (str, os.PathLike)):
            self.model_path = Path(model)
            _check_model_file(self.model_path)
            # As bytes: a Linux file name need not be valid UTF-8.
            native = _engine.Model.from_file(os.fsencode(self.model_path), threads=self.threads,
                                             device=device)
        else:
            raise InputError(f"model must be a path, bytes or None, not {type(model).__name__}")
        self._model = native
        self.mode = mode
        if fast_coverage is None and 0 < native.point_normals < self._fast_coverage:
            self._fast_coverage = native.point_normals
        if self._mode == "fast" and self.fast_coverage > self._model.point_normals:
            raise InputError(f"fast_coverage = {self.fast_coverage} must be at most the model's "
                             f"point_normals ({self._model.point_normals})")
        self._engine = _engine.Engine(
            native,
            threads=self.threads,
            batch_size=int(batch_size or 0),
            memory_budget=max(1, min(int(memory_budget_mb * 2**20), 2**62)),
        )

    @property
    def fast_coverage(self) -> int:
        """Fast mode's minimum patches covering each point; settable (1 <= value <= M)."""
        return self._fast_coverage

    @fast_coverage.setter
    def fast_coverage(self, value: int) -> None:
        if not is_int(value) or value < 1:
            raise InputError(f"fast_coverage must be a positive integer, not {value!r}")
        model = getattr(self, "_model", None)  # None while __init__ sets the default
        if model is not None and 0 < model.point_normals < value:
            raise InputError(f"fast_coverage = {value} must be at most the model's "
                             f"point_normals ({model.point_normals})")
        self._fast_coverage = int(value)

    @property
    def fast_reach(self) -> float:
        """Fast mode's share (0, 1] of a patch's M nearest points it predicts for; settable."""
        return self._fast_reach

    @fast_reach.setter
    def fast_reach(self, value: float) -> None:
        if not is_real(value) or not 0.0 < value <= 1.0:
            raise InputError(f"fast_reach must be in (0, 1], not {value!r}")
        self._fast_reach = float(value)

    @property
    def fast_smoothing(self) -> int:
        """Fast mode's smoothing neighbours (0: none); settable, 0 to MAX_FAST_SMOOTHING."""
        return self._fast_smoothing

    @fast_smoothing.setter
    def fast_smoothing(self, value: int) -> None:
        self._fast_smoothing = _neighbour_count(value, "fast_smoothing")

    @property
    def fast_smoothing_min(self) -> int:
        """Smallest k of fast mode's adaptive smoothing (0: fixed k); settable, 0 to
        MAX_FAST_SMOOTHING."""
        return self._fast_smoothing_min

    @fast_smoothing_min.setter
    def fast_smoothing_min(self, value: int) -> None:
        self._fast_smoothing_min = _neighbour_count(value, "fast_smoothing_min")

    @property
    def fast_seed_share(self) -> float:
        """Share in [0, 1] of each point's seed-head normal blended into fast mode's (0:
        none; see :class:`Engine`); settable."""
        return self._fast_seed_share

    @fast_seed_share.setter
    def fast_seed_share(self, value: float) -> None:
        if not is_real(value) or not 0.0 <= value <= 1.0:
            raise InputError(f"fast_seed_share must be a number in [0, 1], not {value!r}")
        self._fast_seed_share = float(value)

    @property
    def fast_smoothing_fit(self) -> str:
        """Fast mode's smoothing fit, "linear" or "constant" (see :class:`Engine`); settable."""
        return self._fast_smoothing_fit

    @fast_smoothing_fit.setter
    def fast_smoothing_fit(self, value: str) -> None:
        self._fast_smoothing_fit = check_smoothing_fit(value, "fast_smoothing_fit")

    @property
    def patch_size(self) -> int:
        """P, the number of points in each patch the model reads."""
        return int(self._model.patch_size)

    @property
    def mode(self) -> str:
        """``"per-point"`` or ``"fast"``; settable, also to ``"auto"`` (fast needs
        :attr:`has_fast_mode`)."""
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        check_mode(value)
        if value == "auto":
            value = "fast" if self.has_fast_mode else "per-point"
        if value == "fast" and not self.has_fast_mode:
            raise ModelError("mode='fast' needs a model with a patch-to-patch head (output "
                             "'point_normals'); this model has none")
        self._mode = value

    @property
    def has_fast_mode(self) -> bool:
        """Whether the model has a patch-to-patch head (so ``mode="fast"`` works)."""
        return int(self._model.point_normals) > 0

    @property
    def batch_size(self) -> int:
        """Patches per network call."""
        return int(self._engine.batch_size)

    @property
    def metadata(self) -> dict[str, str]:
        """The model's ``metadata_props`` (``hsurf.*`` keys and any others)."""
        return dict(self._model.metadata)

    def estimate(
        self,
        points: object,
        indices: object = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> np.ndarray:
        """Unoriented unit normals.

        Args:
            points: (N, 3) coordinates, or a :class:`Cloud` (reuses its KD-tree).
            indices: optional (B,) integer indices of the points to estimate. In fast mode
                the patches cover these points only, so their rows can differ from a
                whole-cloud run's (per-point mode's do not).
            progress: optional ``progress(done, total)`` called from the calling thread.
        Returns:
            (N, 3) or (B, 3) float32 unit normals. Rows are NaN where all neighbours of the
            point coincide (no normal is defined) or the model gives a zero or non-finite
            vector. An empty cloud or empty `indices` give an empty (0, 3) result. Ctrl-C
            raises KeyboardInterrupt promptly, in both modes (fast mode's seed selection
            included).
        Raises:
            InputError: bad shape/dtype, NaN or inf, indices out of range or not integers, or
                fewer points than the model's patch size.
        """
        if isinstance(points, Cloud):
            cloud = points
            n = len(cloud)
        else:
            array = as_points(points)
            n = array.shape[0]
            cloud = None
        queries = None if indices is None else as_indices(indices, n)
        if progress is not None and not callable(progress):
            raise InputError(f"progress must be a callable progress(done, total) or None, "
                             f"not {progress!r}")
        if n == 0 or (queries is not None and queries.size == 0):
            return np.zeros((0, 3), dtype=np.float32)
        if n < self.patch_size:
            raise InputError(
                f"the cloud has {n} points; this model needs at least {self.patch_size} "
                "(its patch size)"
            )
        if cloud is None:
            cloud = Cloud(array, threads=self.threads)
        if self.mode == "fast" and self.fast_seed_share > 0.0:
            return self._estimate_blend(cloud, queries, progress)
        if self.mode == "fast":
            return self._estimate_fast(cloud, queries, progress)
        return self._engine.estimate(cloud._native, queries, progress)

    def _estimate_blend(
        self,
        cloud: Cloud,
        queries: np.ndarray | None,
        progress: Callable[[int, int], None] | None,
    ) -> np.ndarray:
        """Fast mode blended with per-point mode by `fast_seed_share` (:func:`blend_normals`).
        Progress goes from 0 to 1,000 over both passes (fast mode's, then per-point mode's)."""
        def half(offset: int) -> Callable[[int, int], None] | None:
            if progress is None:
                return None
            return lambda done, total: progress(offset + (500 * done // total if total else 500),
                                                1000)

        fast = self._estimate_fast(cloud, queries, half(0))
        seed = self._engine.estimate(cloud._native, queries, half(500))
        return blend_normals(fast, seed, self.fast_seed_share)

    def _estimate_fast(
        self,
        cloud: Cloud,
        queries: np.ndarray | None,
        progress: Callable[[int, int], None] | None,
    ) -> np.ndarray:
        """Fast mode; repeated indices are estimated once (first occurrences, in order)."""
        inverse = None
        if queries is not None:
            _, first, position = np.unique(queries, return_index=True, return_inverse=True)
            if first.size < queries.size:
                order = np.argsort(first)
                rank = np.empty_like(order)
                rank[order] = np.arange(order.size)
                inverse = rank[position.reshape(-1)]
                queries = queries[first[order]]
                user_progress = progress
                if user_progress is not None:
                    total, unique = inverse.size, order.size

                    def progress(done: int, _: int) -> None:
                        user_progress(done * total // unique, total)
        normals = self._engine.estimate_fast(cloud._native, queries, progress,
                                             coverage=self.fast_coverage,
                                             reach_fraction=self.fast_reach,
                                             smoothing=self.fast_smoothing,
                                             smoothing_angle_scale=SMOOTHING_ANGLE_SCALE,
                                             smoothing_fit=self.fast_smoothing_fit,
                                             smoothing_min=self.fast_smoothing_min)
        return normals if inverse is None else normals[inverse]

    def run_patches(self, patches: np.ndarray) -> np.ndarray:
        """Raw network output (B, 3) float32 in the patch frame for (B, P, 3) float32 patches."""
        try:
            array = np.ascontiguousarray(patches, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise InputError(f"patches cannot be read as a float32 array: {exc}") from exc
        if array.ndim != 3 or array.shape[1:] != (self.patch_size, 3):
            raise InputError(
                f"patches must have shape (B, {self.patch_size}, 3), got {array.shape}"
            )
        return self._model.run(array)


def blend_normals(fast: np.ndarray, seed: np.ndarray, share: float) -> np.ndarray:
    """(Q, 3) float32 unit vectors along (1 - share) fast + share seed, for (Q, 3) fast-mode
    and seed-head normals (any sign: each seed row is turned to its fast row first). A row
    only one of the two knows (finite) takes that one; a row neither knows stays NaN."""
    fast, seed = np.asarray(fast, dtype=np.float64), np.asarray(seed, dtype=np.float64)
    seed = seed * np.where(np.sum(fast * seed, axis=1, keepdims=True) < 0, -1.0, 1.0)
    fast_known = np.isfinite(fast).all(axis=1, keepdims=True)
    seed_known = np.isfinite(seed).all(axis=1, keepdims=True)
    mixed = np.where(fast_known & seed_known, (1.0 - share) * fast + share * seed,
                     np.where(fast_known, fast, seed))
    with np.errstate(invalid="ignore", divide="ignore"):
        mixed /= np.linalg.norm(mixed, axis=1, keepdims=True)
    return mixed.astype(np.float32)


def estimate_normals(
    points: object,
    indices: object = None,
    model: str | os.PathLike[str] | bytes | None = None,
    threads: int | None = None,
    mode: str = "auto",
    fast_coverage: int | None = None,
    fast_smoothing: int = DEFAULT_FAST_SMOOTHING,
    fast_smoothing_min: int = DEFAULT_FAST_SMOOTHING_MIN,
    fast_seed_share: float = 0.0,
) -> np.ndarray:
    """Unit normals (N, 3) or (len(indices), 3) float32 with a one-off :class:`Engine`.

    `points` is (N, 3) float32/float64 or a :class:`Cloud`; `mode`, `fast_coverage`,
    `fast_smoothing`, `fast_smoothing_min` and `fast_seed_share` are as in :class:`Engine`.
    """
    return Engine(model=model, threads=threads, mode=mode, fast_coverage=fast_coverage,
                  fast_smoothing=fast_smoothing, fast_smoothing_min=fast_smoothing_min,
                  fast_seed_share=fast_seed_share).estimate(points, indices)


def runtime_info() -> dict[str, object]:
    """Version and execution providers of the ONNX Runtime hsurf uses."""
    version = ensure_runtime()
    return {"version": version, "providers": list(_engine.available_providers())}
