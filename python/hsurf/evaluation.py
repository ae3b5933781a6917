"""Accuracy of normals on PCPNet-format data, by the PCPNet protocol, against PCA baselines.

For each shape of each list: unoriented angle errors (degrees) on the shape's ``.pidx`` query
points (all points when it has none), its RMSE and PGP (percentage of good points, error
strictly below a threshold). A list's value is the mean over its shapes; the average is the
mean over lists. The model (an :class:`hsurf.Engine`) and PCA at several k run on the same
points, with one KD-tree per shape.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._validation import is_int
from .cloud import Cloud
from .engine import Engine
from .errors import InputError, require
from .io.atomic import atomic_output
from .metrics import angle_errors, pgp, pgp_auc, pgp_curve, rmse
from .pca import pca_normals
from .training.data.pcpnet import Shape, missing_shapes, read_list, read_shape

__all__ = [
    "CURVE_THRESHOLDS",
    "DEFAULT_PCA_K",
    "PGP_THRESHOLDS",
    "Evaluation",
    "ListEvaluation",
    "ShapeEvaluation",
    "evaluate",
    "evaluate_shape",
    "format_report",
    "model_label",
    "pca_label",
    "plot_error_heatmap",
    "plot_pgp_curves",
    "plot_shape_heatmap",
    "resolve_list",
    "write_json",
]

#: PCA neighbourhood sizes evaluated beside the model by default.
DEFAULT_PCA_K = (32, 64, 128)
#: Thresholds (degrees) of the PGP table.
PGP_THRESHOLDS = (5, 10, 15, 20, 25, 30)
#: Thresholds (degrees) of the PGP curve and its AUC: 0 to 90 in steps of 0.5.
CURVE_THRESHOLDS = np.linspace(0.0, 90.0, 181)

QUERY_SOURCE_PIDX = "pidx"
QUERY_SOURCE_ALL = "all points"


@dataclass
class ShapeEvaluation:
    """Errors of every method on one shape.

    Attributes:
        name: shape name.
        n_points: points in the shape.
        query_source: ``"pidx"`` (the shape's query file) or ``"all points"`` (no ``.pidx``).
        query_indices: (Q,) int64 indices of the evaluated points (after ``max_queries``
            subsampling and after dropping points without a valid ground-truth normal).
        errors: method label -> (Q,) float64 unoriented angle errors in degrees (NaN where a
            method gives no normal; NaN counts as 90 degrees in RMSE and PGP).
        seconds: method label -> wall time of its normals on this shape.
        dropped: query points left out because their ground-truth normal is zero or not finite.
    """

    name: str
    n_points: int
    query_source: str
    query_indices: np.ndarray
    errors: dict[str, np.ndarray]
    seconds: dict[str, float]
    dropped: int = 0

    def rmse(self, method: str) -> float:
        """RMSE (degrees) of `method` on this shape."""
        return rmse(self.errors[method])

    def pgp(self, method: str, thresholds: Sequence[int] = PGP_THRESHOLDS) -> dict[int, float]:
        """PGP (percent) of `method` at each threshold (degrees)."""
        return pgp(self.errors[method], thresholds)


@dataclass
class ListEvaluation:
    """One list file: which of its shapes were evaluated, missing or skipped.

    Attributes:
        name: column name (the file's stem).
        path: the list file.
        shapes: names evaluated, in list order.
        missing: names whose ``.xyz`` or ``.normals`` is absent from the folder.
        skipped: name -> reason, for shapes present but not evaluable (e.g. too few points).
    """

    name: str
    path: Path
    shapes: list[str]
    missing: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


@dataclass
class Evaluation:
    """Results of :func:`evaluate`: per shape, aggregated per list and over lists.

    Attributes:
        folder: the PCPNet-format folder.
        methods: method labels in table order (the model first, then PCA by k).
        lists: one entry per list, in the given order.
        shapes: shape name -> its errors (each shape evaluated once even if listed twice).
        model: model information (label, name, path, patch_size, mode) or None without a model.
        max_queries: the query subsampling cap, or None.
        seed: the subsampling seed.
    """

    folder: Path
    methods: list[str]
    lists: list[ListEvaluation]
    shapes: dict[str, ShapeEvaluation]
    model: dict[str, object] | None = None
    max_queries: int | None = None
    seed: int = 0

    def _per_list(
        self, value: Callable[[ShapeEvaluation], np.ndarray]
    ) -> dict[str, np.ndarray | None]:
        """List name -> mean over its shapes of `value(shape)` (None when it has none)."""
        out: dict[str, np.ndarray | None] = {}
        for entry in self.lists:
            values = [value(self.shapes[name]) for name in entry.shapes]
            out[entry.name] = np.mean(values, axis=0) if values else None
        return out

    @staticmethod
    def _with_average(per_list: dict[str, np.ndarray | None], size: int) -> dict[str, np.ndarray]:
        present = [v for v in per_list.values() if v is not None]
        filled = {k: (np.full(size, np.nan) if v is None else np.asarray(v, dtype=np.float64))
                  for k, v in per_list.items()}
        filled["average"] = np.mean(present, axis=0) if present else np.full(size, np.nan)
        return filled

    def rmse_table(self) -> dict[str, dict[str, float]]:
        """method -> {list name: mean RMSE over its shapes, "average": mean over lists} (deg)."""
        table: dict[str, dict[str, float]] = {}
        for method in self.methods:
            per_list = self._per_list(lambda s, m=method: np.array([s.rmse(m)]))
            table[method] = {k: float(v[0]) for k, v in self._with_average(per_list, 1).items()}
        return table

    def pgp_table(
        self, thresholds: Sequence[int] = PGP_THRESHOLDS
    ) -> dict[str, dict[str, dict[int, float]]]:
        """method -> {list name or "average": {threshold deg: mean PGP percent}}."""
        table: dict[str, dict[str, dict[int, float]]] = {}
        for method in self.methods:
            per_list = self._per_list(
                lambda s, m=method: np.array(list(s.pgp(m, thresholds).values()))
            )
            table[method] = {
                k: {int(t): float(x) for t, x in zip(thresholds, v, strict=True)}
                for k, v in self._with_average(per_list, len(thresholds)).items()
            }
        return table

    def curves(self, thresholds: np.ndarray = CURVE_THRESHOLDS) -> dict[str, np.ndarray]:
        """method -> (T,) float64 PGP percent at `thresholds`, averaged like the tables."""
        out = {}
        for method in self.methods:
            per_list = self._per_list(lambda s, m=method: pgp_curve(s.errors[m], thresholds))
            out[method] = self._with_average(per_list, len(thresholds))["average"]
        return out

    def auc(self, thresholds: np.ndarray = CURVE_THRESHOLDS) -> dict[str, float]:
        """method -> normalised area (0-1) under its PGP curve over `thresholds`."""
        return {m: (pgp_auc(thresholds, c) if np.isfinite(c).all() else math.nan)
                for m, c in self.curves(thresholds).items()}

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready summary (NaN written as None)."""
        curves = self.curves()
        seconds = {m: sum(s.seconds.get(m, 0.0) for s in self.shapes.values())
                   for m in self.methods}
        data = {
            "protocol": "PCPNet: unoriented angle RMSE (deg) per shape on .pidx query points "
                        "(all points without .pidx), mean over each list's shapes; average = "
                        "mean over lists; PGP = % of points with error < threshold",
            "folder": str(self.folder),
            "model": self.model,
            "methods": self.methods,
            "max_queries": self.max_queries,
            "seed": self.seed,
            "lists": [
                {"name": e.name, "path": str(e.path), "shapes": e.shapes, "missing": e.missing,
                 "skipped": e.skipped}
                for e in self.lists
            ],
            "rmse": self.rmse_table(),
            "pgp": {m: {k: {str(t): v for t, v in row.items()} for k, row in per.items()}
                    for m, per in self.pgp_table().items()},
            "auc": self.auc(),
            "curve": {"thresholds_deg": CURVE_THRESHOLDS.tolist(),
                      "pgp_percent": {m: c.tolist() for m, c in curves.items()}},
            "seconds": seconds,
            "shapes": [
                {"name": s.name, "points": s.n_points, "queries": int(s.query_indices.size),
                 "query_source": s.query_source, "dropped": s.dropped,
                 "rmse": {m: s.rmse(m) for m in self.methods},
                 "pgp": {m: {str(t): v for t, v in s.pgp(m).items()} for m in self.methods},
                 "seconds": s.seconds}
                for s in self.shapes.values()
            ],
        }
        return _json_safe(data)  # type: ignore[return-value]


def _json_safe(value: object) -> object:
    """Replaces NaN/inf floats by None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def resolve_list(folder: str | os.PathLike[str], name: str | os.PathLike[str]) -> Path:
    """Path of a list file: `name` as given, else under `folder` or `folder`/list, with or
    without an added ``.txt``.

    Raises:
        FileNotFoundError: naming the places looked at.
    """
    given = Path(name)
    candidates = [given]
    if not given.is_absolute():
        for base in (Path(folder), Path(folder) / "list"):
            candidates.append(base / given)
    if given.suffix != ".txt":
        candidates += [c.with_name(c.name + ".txt") for c in list(candidates)]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"list file not found: {name} (looked at {', '.join(str(c) for c in candidates)})"
    )


def _check_pca_k(pca_k: Iterable[int]) -> list[int]:
    out: list[int] = []
    for k in pca_k:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 3:
            raise InputError(f"PCA k must be an integer >= 3, not {k!r}")
        if int(k) not in out:
            out.append(int(k))
    return out


def model_label(engine: Engine) -> str:
    """Table label of a model: ``hsurf (<hsurf.model_name>)``, else the file stem; with
    ``, seed share S`` where fast mode blends in the seed head (`fast_seed_share`)."""
    name = engine.metadata.get("hsurf.model_name")
    if not name:
        name = engine.model_path.stem if engine.model_path is not None else "model"
    if engine.mode == "fast" and engine.fast_seed_share > 0:
        name += f", seed share {engine.fast_seed_share:g}"
    return f"hsurf ({name})"


def pca_label(k: int) -> str:
    """Table label of PCA with k neighbours."""
    return f"PCA k={k}"


def _check_subsample(max_queries: int | None, seed: int) -> None:
    if max_queries is not None and (not is_int(max_queries) or max_queries < 1):
        raise InputError(f"max_queries must be a positive integer or None, not {max_queries!r}")
    if not is_int(seed) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, not {seed!r}")


def needed_points(engine: Engine | None, pca_k: Iterable[int]) -> int:
    """The fewest points a shape needs to be evaluated: the patch size and every k."""
    ks = _check_pca_k(pca_k)
    return max(ks + ([engine.patch_size] if engine is not None else []), default=1)


def _query_indices(shape: Shape, max_queries: int | None, seed: int) -> tuple[np.ndarray, str]:
    if shape.query_indices is not None:
        queries, source = np.asarray(shape.query_indices, dtype=np.int64), QUERY_SOURCE_PIDX
    else:
        queries, source = np.arange(len(shape), dtype=np.int64), QUERY_SOURCE_ALL
    if max_queries is not None and queries.size > max_queries:
        pick = np.random.default_rng(seed).choice(queries.size, size=max_queries, replace=False)
        queries = queries[np.sort(pick)]
    return queries, source


def evaluate_shape(
    shape: Shape,
    engine: Engine | None = None,
    pca_k: Iterable[int] = DEFAULT_PCA_K,
    max_queries: int | None = None,
    seed: int = 0,
    threads: int | None = None,
) -> ShapeEvaluation:
    """Angle errors of the model and of PCA at each k on one shape's query points.

    Args:
        shape: points (N, 3), ground-truth normals (N, 3), optional query indices.
        engine: the model; None evaluates PCA only.
        pca_k: PCA neighbourhood sizes (each >= 3).
        max_queries: evaluate at most this many query points, drawn without replacement with
            `seed` (same draw for a given shape and seed).
        threads: threads of the KD-tree and PCA (default: the engine's, else all CPUs).
    Raises:
        InputError: if the shape has fewer points than the largest k or the patch size, or
            no query point with a ground-truth normal (an empty .pidx, say).
    """
    ks = _check_pca_k(pca_k)
    _check_subsample(max_queries, seed)
    needed = needed_points(engine, ks)
    if len(shape) < needed:
        raise InputError(f"{shape.name} has {len(shape)} points; evaluating needs {needed}")
    queries, source = _query_indices(shape, max_queries, seed)
    truth = np.asarray(shape.normals, dtype=np.float64)[queries]
    length = np.linalg.norm(truth, axis=1)
    valid = np.isfinite(length) & (length > 0)
    dropped = int(np.count_nonzero(~valid))
    queries, truth = queries[valid], truth[valid]
    if queries.size == 0:
        raise InputError(f"{shape.name} has no query point with a ground-truth normal "
                         f"({source}; {dropped} with a zero or non-finite normal)")

    cloud = Cloud(shape.points, threads=threads if threads is not None
                  else (engine.threads if engine is not None else None))
    cloud.knn(np.zeros(1, dtype=np.int64), 1)  # builds the KD-tree outside the timings
    runs: list[tuple[str, Callable[[], np.ndarray]]] = []
    if engine is not None:
        runs.append((model_label(engine), lambda: engine.estimate(cloud, queries)))
    for k in ks:
        runs.append((pca_label(k), lambda k=k: pca_normals(cloud, k=k, indices=queries)))
    errors: dict[str, np.ndarray] = {}
    seconds: dict[str, float] = {}
    for label, compute in runs:
        start = time.perf_counter()
        normals = compute() if queries.size else np.zeros((0, 3), dtype=np.float32)
        seconds[label] = time.perf_counter() - start
        errors[label] = angle_errors(normals, truth)
    return ShapeEvaluation(shape.name, len(shape), source, queries, errors, seconds, dropped)


def evaluate(
    folder: str | os.PathLike[str],
    lists: Sequence[str | os.PathLike[str]],
    engine: Engine | None = None,
    pca_k: Iterable[int] = DEFAULT_PCA_K,
    max_queries: int | None = None,
    seed: int = 0,
    threads: int | None = None,
    log: Callable[[str], None] | None = None,
) -> Evaluation:
    """Evaluate the model and PCA on the shapes of one or more PCPNet list files.

    Args:
        folder: PCPNet-format folder (``<name>.xyz``, ``<name>.normals``, optional ``.pidx``).
        lists: list files (see :func:`resolve_list`); each becomes a column named by its stem.
        engine: the model; None evaluates PCA only.
        pca_k: PCA neighbourhood sizes.
        max_queries: cap on query points per shape (seeded subsample) for quick runs.
        seed: subsampling seed.
        threads: threads for the KD-tree and PCA (default: the engine's, else all CPUs).
        log: called with one line per shape as it is evaluated.
    Returns:
        The :class:`Evaluation`. Listed shapes absent from `folder` are recorded in each
        list's ``missing`` and skipped; shapes too small for a method in ``skipped``.
    Raises:
        FileNotFoundError: a list file is missing.
        PcpnetFormatError: a shape's file is malformed.
    """
    folder = Path(folder)
    ks = _check_pca_k(pca_k)
    _check_subsample(max_queries, seed)
    methods = ([model_label(engine)] if engine is not None else []) + [pca_label(k) for k in ks]
    entries: list[ListEvaluation] = []
    shapes: dict[str, ShapeEvaluation] = {}
    failures: dict[str, str] = {}
    used_names: set[str] = {"average"}  # the column of the mean over lists
    for list_name in lists:
        path = resolve_list(folder, list_name)
        column = path.stem
        while column in used_names:
            column += "'"
        used_names.add(column)
        names = list(dict.fromkeys(read_list(path)))
        absent = set(missing_shapes(folder, names))
        entry = ListEvaluation(column, path, [], [n for n in names if n in absent])
        for name in names:
            if name in absent:
                continue
            if name not in shapes and name not in failures:
                shape = read_shape(folder, name, finite_normals=False)
                try:
                    shapes[name] = evaluate_shape(shape, engine, ks, max_queries, seed, threads)
                except InputError as exc:
                    failures[name] = str(exc)
                if log is not None:
                    done = shapes.get(name)
                    log(f"{column}: {name}: " + (
                        f"{done.query_indices.size:,} of {len(shape):,} points "
                        f"({done.query_source})" if done else f"skipped ({failures[name]})"))
            if name in failures:
                entry.skipped[name] = failures[name]
            else:
                entry.shapes.append(name)
        entries.append(entry)
    model = None
    if engine is not None:
        model = {
            "label": methods[0],
            "name": engine.metadata.get("hsurf.model_name"),
            "path": str(engine.model_path) if engine.model_path is not None else None,
            "patch_size": engine.patch_size,
            "mode": engine.mode,
            "fast_seed_share": engine.fast_seed_share if engine.mode == "fast" else 0.0,
        }
    return Evaluation(folder, methods, entries, shapes, model, max_queries, seed)


def _number(value: float, width: int) -> str:
    return f"{value:{width}.2f}" if math.isfinite(value) else f"{'n/a':>{width}}"


def _display_names(names: list[str]) -> tuple[list[str], str]:
    """Column headers with a prefix shared by all names (up to a '_') cut off, and the prefix."""
    if len(names) < 2:
        return names, ""
    prefix = os.path.commonprefix(names)
    prefix = prefix[: prefix.rfind("_") + 1] if "_" in prefix else ""
    if not prefix or any(len(n) == len(prefix) for n in names):
        return names, ""
    return [n[len(prefix):] for n in names], prefix


def format_report(evaluation: Evaluation, per_shape: bool = True) -> str:
    """The text report: RMSE table (a column per list plus the average), PGP table, notes."""
    methods = evaluation.methods
    width = max([len(m) for m in methods] + [6]) + 2
    lines: list[str] = []
    columns = [e.name for e in evaluation.lists]
    headers, prefix = _display_names(columns)
    headers = headers + ["average"]
    colw = max([len(h) for h in headers] + [7]) + 2
    counts = ", ".join(f"{e.name} {len(e.shapes)}" for e in evaluation.lists)
    lines.append(f"shapes evaluated per list: {counts}")
    if evaluation.max_queries is not None:
        lines.append(f"query points subsampled to at most {evaluation.max_queries:,} per shape "
                     f"(seed {evaluation.seed})")
    lines.append("")
    lines.append("RMSE (unoriented angle, degrees; mean over each list's shapes"
                 + (f"; lists {prefix}*" if prefix else "") + ")")
    lines.append(f"{'method':<{width}}" + "".join(f"{h:>{colw}}" for h in headers))
    table = evaluation.rmse_table()
    for method in methods:
        row = table[method]
        lines.append(f"{method:<{width}}"
                     + "".join(_number(row[c], colw) for c in columns + ["average"]))
    lines.append("")
    lines.append("PGP (% of query points with error < threshold; mean over lists), AUC 0-90 deg")
    thresholds = PGP_THRESHOLDS
    lines.append(f"{'method':<{width}}" + "".join(f"{str(t) + ' deg':>9}" for t in thresholds)
                 + f"{'AUC':>8}")
    pgp_rows = evaluation.pgp_table(thresholds)
    auc = evaluation.auc()
    for method in methods:
        row = pgp_rows[method]["average"]
        lines.append(f"{method:<{width}}" + "".join(_number(row[t], 9) for t in thresholds)
                     + (f"{auc[method]:8.3f}" if math.isfinite(auc[method]) else f"{'n/a':>8}"))
    if per_shape and evaluation.shapes:
        lines.append("")
        namew = max(len(n) for n in evaluation.shapes) + 2
        short = ["model" if evaluation.model and m == evaluation.model["label"] else m
                 for m in methods]
        shortw = max([len(m) for m in short] + [8]) + 2
        lines.append(f"per shape (RMSE, degrees; model = {evaluation.model['label']})"
                     if evaluation.model else "per shape (RMSE, degrees)")
        lines.append(f"{'shape':<{namew}}{'points':>9}{'queries':>9}  {'query points':<13}"
                     + "".join(f"{m:>{shortw}}" for m in short))
        for s in evaluation.shapes.values():
            lines.append(f"{s.name:<{namew}}{s.n_points:>9,}{s.query_indices.size:>9,}  "
                         f"{s.query_source:<13}"
                         + "".join(_number(s.rmse(m), shortw) for m in methods))
    notes = []
    no_pidx = [s.name for s in evaluation.shapes.values() if s.query_source == QUERY_SOURCE_ALL]
    if no_pidx:
        subsampled = " (before the --max-queries subsample)" if evaluation.max_queries else ""
        notes.append(f"no .pidx file, all points used as queries{subsampled}: "
                     f"{', '.join(no_pidx)}")
    for entry in evaluation.lists:
        if entry.missing:
            shown = ", ".join(entry.missing[:8]) + (
                f", ... (+{len(entry.missing) - 8} more)" if len(entry.missing) > 8 else "")
            notes.append(f"{entry.name}: {len(entry.missing)} listed shape(s) missing from the "
                         f"folder, skipped: {shown}")
        for name, reason in entry.skipped.items():
            notes.append(f"{entry.name}: {name} skipped: {reason}")
        if not entry.shapes:
            notes.append(f"{entry.name}: no shape evaluated (left out of the average)")
    dropped = {s.name: s.dropped for s in evaluation.shapes.values() if s.dropped}
    for name, count in dropped.items():
        notes.append(f"{name}: {count} query point(s) without a valid ground-truth normal left out")
    if notes:
        lines.append("")
        lines.append("notes:")
        lines += [f"  - {n}" for n in notes]
    return "\n".join(lines)


def write_json(evaluation: Evaluation, path: str | os.PathLike[str]) -> None:
    """Write :meth:`Evaluation.to_dict` to `path` (atomically)."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(evaluation.to_dict(), indent=1) + "\n", encoding="utf-8")


def _pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    require("matplotlib", "eval", "plots")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_pgp_curves(
    evaluation: Evaluation, path: str | os.PathLike[str], title: str | None = None
) -> None:
    """PNG of PGP (percent of good points) against the angle threshold 0-90 degrees.

    One curve per method, averaged like the tables; the legend gives each method's AUC.
    """
    plt = _pyplot()
    curves = evaluation.curves(CURVE_THRESHOLDS)
    auc = evaluation.auc(CURVE_THRESHOLDS)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    try:
        model = evaluation.model["label"] if evaluation.model else None
        # PCA first, the model last and dashed, so it stays visible where curves coincide.
        for method in sorted(curves, key=lambda m: m == model):
            style = dict(color="black", ls="--", lw=2.0) if method == model else dict(lw=1.6)
            ax.plot(CURVE_THRESHOLDS, curves[method], label=f"{method} (AUC {auc[method]:.3f})",
                    **style)
        ax.set_xlim(0, 90)
        ax.set_ylim(0, 100)
        ax.set_xticks(range(0, 91, 10))
        ax.set_xlabel("angle threshold (degrees)")
        ax.set_ylabel("percentage of good points (%)")
        names = ", ".join(e.name for e in evaluation.lists)
        ax.set_title(title or f"PGP curve: {names}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        with atomic_output(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)


def plot_error_heatmap(
    points: np.ndarray,
    errors: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    title: str = "",
    max_error: float = 45.0,
    max_points: int = 30_000,
    seed: int = 0,
) -> None:
    """PNG of points coloured by angle error, one 3-D scatter panel per method.

    Args:
        points: (Q, 3) positions of the evaluated points.
        errors: method label -> (Q,) angle errors in degrees (NaN drawn as 90).
        max_error: errors at or above this many degrees share the top colour.
        max_points: at most this many points are drawn (a seeded subsample, same for all
            panels).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must have shape (Q, 3), got {points.shape}")
    for method, e in errors.items():
        if np.shape(e) != (points.shape[0],):
            raise InputError(f"errors of {method} must have shape ({points.shape[0]},)")
    if not errors:
        raise InputError("no errors to draw")
    plt = _pyplot()
    shown = np.arange(points.shape[0])
    if shown.size > max_points:
        shown = np.sort(np.random.default_rng(seed).choice(shown.size, max_points,
                                                           replace=False))
    p = points[shown]
    count = len(errors)
    cols = min(count, 2)
    rows = (count + cols - 1) // cols
    fig = plt.figure(figsize=(5.2 * cols, 4.8 * rows + 0.6), dpi=100)
    try:
        centre = (p.max(axis=0) + p.min(axis=0)) / 2 if p.size else np.zeros(3)
        half = float((p.max(axis=0) - p.min(axis=0)).max()) / 2 if p.size else 1.0
        half = half or 1.0
        size = float(np.clip(8000.0 / max(len(p), 1), 0.3, 12.0))  # marker area, points^2
        scatter = None
        for i, (method, e) in enumerate(errors.items()):
            ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
            value = np.where(np.isnan(e), 90.0, np.asarray(e, dtype=np.float64))
            scatter = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=value[shown], cmap="turbo",
                                 vmin=0.0, vmax=max_error, s=size, linewidths=0,
                                 depthshade=False)
            for axis, c in zip("xyz", centre, strict=True):
                getattr(ax, f"set_{axis}lim")(c - half, c + half)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=25, azim=-60)
            ax.set_axis_off()
            ax.set_title(f"{method}: RMSE {rmse(value):.2f} deg", fontsize=9)
        if title:
            fig.suptitle(title, fontsize=10)
        bar = fig.colorbar(scatter, ax=fig.axes, shrink=0.7, pad=0.02)
        bar.set_label(f"angle error (degrees, clipped at {max_error:g})")
        with atomic_output(path) as tmp:
            fig.savefig(tmp, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)


def plot_shape_heatmap(
    evaluation_of_shape: ShapeEvaluation,
    points: np.ndarray,
    path: str | os.PathLike[str],
    methods: Sequence[str] | None = None,
    max_error: float = 45.0,
) -> None:
    """Heat-map PNG of one evaluated shape; `points` is the shape's full (N, 3) array."""
    s = evaluation_of_shape
    chosen = list(methods) if methods is not None else list(s.errors)
    plot_error_heatmap(
        np.asarray(points)[s.query_indices], {m: s.errors[m] for m in chosen}, path,
        title=f"{s.name}: {s.query_indices.size:,} of {s.n_points:,} points ({s.query_source})",
        max_error=max_error,
    )
