"""Ships a training checkpoint as the default model, with its model card.

1. Exports CHECKPOINT to python/hsurf/models/default.onnx (parity-checked, see hsurf export).
2. Measures the exported model through the native engine on the held-out validation split
   (the same seeded shapes and variants training validates on, which training never sees),
   side by side with PCA at k = 32, 64, 128 on the same points: fast mode and PCA on every
   point of each cloud, and everything on the split's query points.
3. Writes python/hsurf/models/MODEL_CARD.md and MODEL_CARD.json from the checkpoint's
   recorded training summary and those measurements.

    python export/make_default_model.py training_runs/p256/weights.pt --data ../shared/data
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import hsurf
from hsurf.commands._argtypes import unit_share
from hsurf.engine import DEFAULT_FAST_COVERAGE as DEFAULT_COVERAGE
from hsurf.engine import DEFAULT_FAST_SMOOTHING as DEFAULT_SMOOTHING
from hsurf.metrics import angle_errors, rmse
from hsurf.training.config import WEIGHT_CHOICES
from hsurf.training.dataset import VARIANTS, DataConfig, validation_clouds
from hsurf.training.export import export_checkpoint
from hsurf.training.train import (
    TrainConfig,
    checkpoint_stages,
    cpu_model_name,
    last_validation_at,
    learning_rate,
    load_checkpoint,
)

MODELS = Path(__file__).resolve().parents[1] / "python" / "hsurf" / "models"
PCA_K = (32, 64, 128)
#: fast_seed_share of the card's blended row: chosen on the tuning clouds, which are neither
#: training nor validation data (bench/seed_blend.py --shapes 8; see the README).
SEED_SHARE = 0.25


def fast_row(coverage: int, smoothing: int) -> str:
    """Row name of fast mode: "hsurf fast" at the Engine's defaults, else with " cN" (coverage
    N) and/or " sK" (smoothing over K neighbours, s0: none) appended."""
    return ("hsurf fast" + (f" c{coverage}" if coverage != DEFAULT_COVERAGE else "")
            + (f" s{smoothing}" if smoothing != DEFAULT_SMOOTHING else ""))


def indices_row(row: str, seed_share: float = 0.0) -> str:
    """Row name of fast mode asked for the query points only (`indices`), optionally blended
    with the seed head (`fast_seed_share`)."""
    return f"{row} (indices)" + (f", seed share {seed_share:g}" if seed_share else "")


def measure(model_path: Path, data_config: DataConfig, threads: int,
            fast_settings: tuple[tuple[int, int], ...] = ((DEFAULT_COVERAGE, DEFAULT_SMOOTHING),),
            seed_share: float = SEED_SHARE) -> dict:
    """RMSE (degrees) per variant for the model and PCA at each k, on the same points.

    Two tables. ``rmse``: on the split's query points (`val_queries` per cloud), per-point mode,
    fast mode and PCA. ``rmse_every_point``: fast mode and PCA scored on every point of each
    cloud; with 1,000 times the points, its sampling noise is far smaller (on 100 queries a
    cloud's RMSE can hinge on 2 or 3 points near an edge). For each (coverage, smoothing) in
    `fast_settings` (with a model that has a point head), fast mode is run on every point of
    each cloud, as a user would run it on a scene; per-point mode only on the queries. Fast
    mode is also asked for the queries alone (``indices``, as ``hsurf eval`` asks), and so
    again with the seed head blended in at `seed_share` (0: no such row); those rows are in
    ``rmse`` only.
    """
    engine = hsurf.Engine(model_path, threads=threads)
    settings = tuple(fast_settings) if engine.has_fast_mode else ()
    at_queries: dict[str, dict[str, list[float]]] = {}
    every_point: dict[str, dict[str, list[float]]] = {}
    shares = (0.0, seed_share) if seed_share else (0.0,)
    seconds = {"hsurf": 0.0, **{fast_row(*c): 0.0 for c in settings},
               **{indices_row(fast_row(*c), s): 0.0 for c in settings for s in shares}}
    counts = dict.fromkeys(seconds, 0)
    sizes: list[int] = []
    start = time.perf_counter()
    for item in validation_clouds(data_config):
        cloud = hsurf.Cloud(item.points, threads=threads)
        engine.mode = "per-point"
        t0 = time.perf_counter()
        queried = {"hsurf": engine.estimate(cloud, indices=item.queries)}
        seconds["hsurf"] += time.perf_counter() - t0
        counts["hsurf"] += len(item.queries)
        whole: dict[str, np.ndarray] = {}
        engine.mode = "fast"
        for coverage, smoothing in settings:
            engine.fast_coverage, engine.fast_smoothing = coverage, smoothing
            row = fast_row(coverage, smoothing)
            t0 = time.perf_counter()
            whole[row] = engine.estimate(cloud)
            seconds[row] += time.perf_counter() - t0
            counts[row] += len(cloud)
            for share in shares:
                engine.fast_seed_share = share
                name = indices_row(row, share)
                t0 = time.perf_counter()
                queried[name] = engine.estimate(cloud, indices=item.queries)
                seconds[name] += time.perf_counter() - t0
                counts[name] += len(item.queries)
            engine.fast_seed_share = 0.0
        sizes.append(len(cloud))
        for k in PCA_K:
            whole[f"PCA k={k}"] = hsurf.pca_normals(cloud, k=k)
        queried.update({method: normals[item.queries] for method, normals in whole.items()})
        for table, rows, truth in ((at_queries, queried, item.normals[item.queries]),
                                   (every_point, whole, item.normals)):
            for method, normals in rows.items():
                table.setdefault(method, {}).setdefault(item.variant, []).append(
                    rmse(angle_errors(normals, truth)))
    speed = {m: counts[m] / seconds[m] for m in seconds if seconds[m] > 0}
    return {"rmse": _mean_per_variant(at_queries),
            "rmse_every_point": _mean_per_variant(every_point),
            "seconds": time.perf_counter() - start, "threads": threads,
            "machine": cpu_model_name(),
            "points_per_second": speed, "fast_settings": [list(c) for c in settings],
            "seed_share": seed_share,
            "smoothing_fit": engine.fast_smoothing_fit,
            "smoothing_min": engine.fast_smoothing_min,
            "queries_per_shape_and_variant": data_config.val_queries,
            "points_per_cloud": [min(sizes), max(sizes)]}


def _mean_per_variant(per_cloud: dict[str, dict[str, list[float]]]) -> dict:
    """{method: {variant: mean of the clouds' RMSEs, ..., "average": mean over variants}}."""
    table = {method: {variant: float(np.mean(values)) for variant, values in variants.items()}
             for method, variants in per_cloud.items()}
    for row in table.values():
        row["average"] = float(np.mean([row[v] for v in VARIANTS]))
    return table


def print_table(results: dict) -> None:
    cols = [*VARIANTS, "average"]
    for key, title in (("rmse", "query points"), ("rmse_every_point", "every point")):
        width = max(16, *(len(method) + 2 for method in results[key]))
        print(f"{title}:\n{'method':<{width}}" + "".join(f"{c:>12}" for c in cols))
        for method, row in results[key].items():
            print(f"{method:<{width}}" + "".join(f"{row[c]:12.2f}" for c in cols))
    for method, rate in results["points_per_second"].items():
        print(f"{method}: {rate:.0f} points/s with {results['threads']} thread(s)")


def _row_order(method: str) -> tuple:
    """hsurf rows first (by name), then PCA by k (a table read back from JSON is sorted)."""
    if method.startswith("PCA k="):
        return (1, int(method.removeprefix("PCA k=")), method)
    return (0, 0, method)


def _markdown_table(table: dict) -> str:
    cols = [*VARIANTS, "average"]
    lines = ["| method | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for method in sorted(table, key=_row_order):
        row = table[method]
        lines.append(f"| {method} | " + " | ".join(f"{row[c]:.2f}" for c in cols) + " |")
    return "\n".join(lines)


def _verdicts(table: dict) -> str:
    """Per hsurf row: columns where it beats the best PCA, and its ratio to PCA k=128."""
    cols = [*VARIANTS, "average"]
    best_pca = {c: min(table[f"PCA k={k}"][c] for k in PCA_K) for c in cols}
    pca128 = table["PCA k=128"]["average"]
    verdicts = []
    for method in sorted(table, key=_row_order):
        row = table[method]
        if not method.startswith("hsurf"):
            continue
        wins = [c for c in cols if row[c] < best_pca[c]]
        losses = [c for c in cols if c not in wins]
        verdicts.append(
            f"- `{method}`: better than the best PCA in {len(wins)} of {len(cols)} columns"
            + (f" (not in: {', '.join(losses)})" if losses else "")
            + f"; average / PCA(k=128) average = {row['average'] / pca128:.3f}.")
    return "\n".join(verdicts)


#: Rows of the trainer's validation records: (key prefix, what the row measures).
TRAINER_ROWS = (
    ("", "seed normal"),
    ("points:", "point head, each patch's points"),
    ("points_merged:", "point head, weighted as fast mode merges"),
    ("pca_patch:", "PCA axis of the patch (reference)"),
)


def weights_prefix(meta: dict) -> str:
    """Key prefix of the shipped weights in the trainer's validation records: "average:"
    when the file holds the run's weight average, "" when it holds the last step's."""
    training = json.loads(meta["hsurf.training"])
    return "average:" if training.get("weights") == "average" else ""


def trainer_validation_table(record: dict, prefix: str) -> str:
    """Markdown table of one validation record of the run, for the weights `prefix` names
    (the PCA row is the same for any weights). Rows the record lacks are left out."""
    cols = [*VARIANTS, "average"]
    lines = ["| measure | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for key, title in TRAINER_ROWS:
        full = key if key == "pca_patch:" else prefix + key
        values = [record.get(full + v) for v in VARIANTS]
        if any(v is None for v in values):
            continue
        values.append(float(np.mean(values)))
        lines.append(f"| {title} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    return "\n".join(lines)


def wall_time_text(state: dict) -> str:
    """The run's optimisation time, split by the machines it was recorded on."""
    total = state.get("wall_seconds") or 0.0
    per_machine = state.get("hardware_seconds") or {}
    if not per_machine:
        return (f"{total / 3600:.2f} h (the checkpoint names only the machine of its last "
                f"session, {state.get('hardware')}; it predates the record of time per machine)")
    parts = [f"{seconds / 3600:.2f} h on {machine}" for machine, seconds in per_machine.items()]
    unrecorded = total - sum(per_machine.values())
    if unrecorded > 60:
        parts.append(f"{unrecorded / 3600:.2f} h before the run recorded time per machine")
    return f"{total / 3600:.2f} h: " + "; ".join(parts)


def data_text(state: dict) -> str:
    """The training data of the run in words, from its recorded description and data config."""
    described = state.get("data_description") or {}
    corruption = described.get("corruption") or {}
    config = state.get("data_config") or {}
    real = described.get("real_shapes") or []
    parts = [f"synthetic shapes from {described.get('synthetic', 'the shape generator')}"]
    if real:
        parts[0] += (f" and the real shapes {', '.join(real)} (a share "
                     f"{config.get('real_fraction', '?')} of the training clouds)")
    if corruption.get("noise_levels"):
        parts.append("Gaussian noise of " + ", ".join(
            f"{100 * level:g}" for level in corruption["noise_levels"])
            + " % of the bounding-box diagonal")
    if corruption.get("density_weights"):
        parts.append("density variants uniform / gradient / striped in shares "
                     + " / ".join(f"{w:g}" for w in corruption["density_weights"]))
    return "; ".join(parts) + "."


def card_text(meta: dict, state: dict, results: dict) -> str:
    model = results["rmse"]["hsurf"]
    fewest, most = results["points_per_cloud"]
    history = state.get("history") or []
    last = history[-1] if history else {}
    prefix = weights_prefix(meta)
    config = json.loads(meta["hsurf.config"])
    head = "yes" if config.get("point_head") else "no"
    tc = state["train_config"]
    kind = "the weight average" if prefix else "the last step"
    last_val = (f"at {last['patches_seen']:,} patches, patch size "
                f"{last.get('patch_size', state['model_config']['patch_size'])}, the weights "
                f"shipped here ({kind}; unoriented RMSE, degrees, in the patch frame):\n\n"
                + trainer_validation_table(last, prefix) + "\n") if last else "none.\n"
    stages = checkpoint_stages(state)
    stage_text = "\n".join(
        f"  - from {st['from_patches']:,} patches (step {st['from_step']:,}): patch size "
        f"{st['model_config']['patch_size']}, point head "
        f"{'yes' if st['model_config'].get('point_head') else 'no'}, learning rate "
        f"{learning_rate(TrainConfig.from_dict(st['schedule']), st['from_patches']):.0e} "
        f"at its start, decay every {st['schedule']['decay_every_patches']:,} patches"
        + (f", point loss weight {st['schedule'].get('point_loss_weight', 1.0):g}"
           + (", its points weighed as fast mode merges them"
              if st['schedule'].get('point_loss_weighting') == "merge" else "")
           if st['model_config'].get('point_head') else "")
        + (", density variants (uniform, gradient, striped) "
           + " / ".join(f"{w:g}" for w in st["density_weights"])
           if "density_weights" in st else "")
        for st in stages)
    stage_val = ""
    sizes = [st["model_config"]["patch_size"] for st in stages]
    if len(set(sizes)) > 1:
        stage_val = ("- Last validation at each patch size (same split, seed normal in the patch "
                     "frame, RMSE: average, clean, 1.2 % noise; the shipped kind of weights "
                     "where the record has them):\n")
        for size in dict.fromkeys(sizes):
            rec = last_validation_at(state, size)
            if rec:
                pre = prefix if prefix + "clean" in rec else ""
                used = "weight average" if pre else "last step"
                mean = float(np.mean([rec[pre + v] for v in VARIANTS]))
                stage_val += (f"  - patch {size}, at {rec['patches_seen']:,} patches ({used}): "
                              f"{mean:.2f}, {rec[pre + 'clean']:.2f}, "
                              f"{rec[pre + 'noise_1.2%']:.2f}\n")
        why = (f"training began at patch {sizes[0]}: for the same CPU time a smaller patch sees "
               "more training patches. Every layer works per point or per (point, neighbour) "
               "pair, so the same weights run at any patch size; the run went on at patch "
               f"{sizes[-1]} from them, because a larger patch averages noise over more points "
               "(validation of each stage under Training).")
    else:
        why = ("for the same CPU time a smaller patch sees more training patches and runs "
               "faster.")
    training = json.loads(meta["hsurf.training"])
    if training.get("weights") == "average":
        average = training["average"]
        weights_text = (f"the run's exponential moving average of the weights, decay "
                        f"{average['ema_decay']} per step (about the last "
                        f"{1 / (1 - average['ema_decay']):,.0f} steps), kept since step "
                        f"{average['since_step']:,}.")
    else:
        weights_text = "those of the last step."
    speed = results["training_speed"]
    precision = "bf16 autocast" if speed.get("bf16", True) else "float32"
    if speed.get("point_head"):
        precision += ", point head included,"
    speed_text = ", ".join(f"patch {p}: {speed['rates'][p]:.1f} patches/s"
                           for p in sorted(speed["rates"], key=int))
    rates = "; ".join(f"{m}: {r:.0f} points/s" for m, r in results["points_per_second"].items())
    machine = f" of {results['machine']}" if results.get("machine") else ""
    fast_note = ""
    for coverage, smoothing in results.get("fast_settings", ()):
        diff = results["rmse"][fast_row(coverage, smoothing)]["average"] - model["average"]
        fast_note += (f"Fast mode (`mode=\"fast\"`, `fast_coverage={coverage}`, "
                      f"`fast_smoothing={smoothing}`, run on every point of each cloud) minus "
                      f"per-point average: {diff:+.2f} degrees.\n")
    smoothing_min = results.get("smoothing_min", 0)
    adaptive = (f", adaptive from `fast_smoothing_min` = {smoothing_min}"
                if 1 < smoothing_min < DEFAULT_SMOOTHING else "")
    rows = [fast_row(*setting) for setting in results.get("fast_settings", ())]
    indices_text = ""
    if any(indices_row(row) in results["rmse"] for row in rows):
        indices_text = (" ` (indices)`: fast mode asked for the queries only (`indices`), as "
                        "`hsurf eval` and `estimate_normals(points, indices=...)` ask at "
                        "their defaults; its patches then cover those points alone.")
    share = results.get("seed_share", 0.0)
    if share and any(indices_row(row, share) in results["rmse"] for row in rows):
        indices_text += (f" `, seed share {share:g}`: the same with `fast_seed_share={share:g}` "
                         "(`hsurf eval --fast-seed-share`), each query's fast-mode normal "
                         "blended with its own patch's seed-head normal; the share was chosen "
                         "on tuning clouds that are neither training nor validation data "
                         "(`bench/seed_blend.py`).")
    return f"""# Model card: {meta['hsurf.model_name']}

The default model shipped in `python/hsurf/models/default.onnx`, produced by
`export/make_default_model.py` (all figures below were measured by that script or recorded by
the training run; nothing is typed in by hand).

## What it is
HSurf-Net (NeurIPS 2022) with patch size {config['patch_size']} (published: 700), kNN
{config['knn']}, otherwise the published widths; point head: {head}
(patch-to-patch "fast" mode). Configuration: `hsurf.config` in the file's metadata.
Why this configuration: {why} Training steps measured by this script (batch 32,
{speed['threads']} threads, {precision} as the run trains): {speed_text}.

## Training
- Data: {data_text(state)}
- Held out (never trained on): the validation split of `hsurf.training.dataset.validation_clouds`
  (seed {state['data_config']['val_seed']}: {state['data_config']['val_synthetic_shapes']} synthetic
  shapes plus {', '.join(state['data_config']['val_pcpnet'])}, each under every variant).
- Steps: {state['step']:,}; patches seen: {state['patches_seen']:,}; batch
  {tc['batch_size']}; Adam, lr = {tc['lr']} x {tc['lr_decay']} ^ (patches seen // the stage's
  decay period). Stages of the run (each went on from the previous one's weights; a run that
  began before stages were recorded shows its first stage with the configuration it had then,
  and earlier changes only in its `log.jsonl`):
{stage_text}
- Weights: {weights_text}
- Wall time of the optimisation steps: {wall_time_text(state)}.
{stage_val}- Last validation recorded by the run, {last_val}
## Accuracy on the validation split (unoriented RMSE, degrees)
Through the native engine (`hsurf`: per-point mode; `hsurf fast`: fast mode at the defaults
`fast_coverage` = {DEFAULT_COVERAGE} and `fast_smoothing` = {DEFAULT_SMOOTHING}, fit
{results.get('smoothing_fit', 'constant')}{adaptive}; ` cN`:
`fast_coverage` = N; ` sK`: `fast_smoothing` = K, s0 without smoothing), PCA on the same
points. Each figure is the mean over the split's shapes of each cloud's RMSE.

### Every point of each cloud ({fewest:,} to {most:,} per cloud)
Fast mode and PCA, scored on every point. This is the table to read: on
{results['queries_per_shape_and_variant']} query points a cloud's RMSE can hinge on two or three
points near an edge, here on thousands.

{_markdown_table(results['rmse_every_point'])}

{_verdicts(results['rmse_every_point'])}

### The split's {results['queries_per_shape_and_variant']} query points per cloud
Per-point mode (too slow to run on every point: {results['points_per_second']['hsurf']:.0f}
points/s) with fast mode and PCA at the same points. `hsurf fast` is read at the queries from
the run on every point above;{indices_text}

{_markdown_table(results['rmse'])}

{_verdicts(results['rmse'])}

Speed in this measurement ({results['threads']} thread(s){machine}; estimated points per
second, so query points for the rows asked at the queries): {rates}.
{fast_note}
The target is an average <= 0.62 x PCA(k=128)'s (the paper's ratio on PCPNet is
10.11 / 16.25 = 0.62). The engine's default mode (`mode="auto"`) runs this model in fast mode
at coverage {DEFAULT_COVERAGE} with smoothing over {DEFAULT_SMOOTHING} neighbours (fit
{results.get('smoothing_fit', 'constant')}{adaptive}): the `hsurf fast` row on whole clouds, and the
`hsurf fast (indices)` row where only the query points are asked for.
"""


def training_speed(patch_sizes: tuple[int, ...], threads: int, bf16: bool = True,
                   model_config: dict | None = None) -> dict:
    """Training patches/s (forward + loss + backward + Adam, batch 32) per patch size.

    The network is the run's (`model_config`, point head included) at each patch size, trained
    as ``hsurf train`` trains it: its loss, `bf16` autocast or float32, freed memory kept.
    """
    import torch

    from hsurf.training.config import ModelConfig
    from hsurf.training.memory import retain_freed_memory
    from hsurf.training.model import HSurfNet
    from hsurf.training.train import seed_point_targets, training_loss

    retain_freed_memory()  # runs last: the accuracy and speed figures above are unaffected
    torch.set_num_threads(threads)
    base = ModelConfig.from_dict(model_config or {})
    rates = {}
    for size in patch_sizes:
        torch.manual_seed(0)
        config = dataclasses.replace(base, patch_size=size)
        model = HSurfNet(config).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=5e-4)
        x = torch.nn.functional.normalize(torch.randn(32, size, 3), dim=-1)
        x[:, 0] = 0.0
        gt = torch.nn.functional.normalize(torch.randn(32, 3), dim=-1)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                outputs = model(x)
            points = seed_point_targets(outputs, gt)
            loss, _ = training_loss(outputs, x, gt, points)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            times.append(time.perf_counter() - t0)
        rates[size] = 32 / min(times[1:])
    return {"rates": rates, "threads": threads, "bf16": bf16, "point_head": bool(base.point_head)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, nargs="?")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--name", default=None)
    parser.add_argument("--weights", choices=WEIGHT_CHOICES, default="auto",
                        help="the run's weight average (auto: if it kept one) or the weights "
                        "of its last step")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fast-coverage", type=int, nargs="*", default=[DEFAULT_COVERAGE],
                        metavar="N", help="fast-mode rows at these coverages (none: no fast "
                        f"row; default: {DEFAULT_COVERAGE}, the engine's default)")
    parser.add_argument("--fast-smoothing", type=int, nargs="+", default=[DEFAULT_SMOOTHING],
                        metavar="K", help="... and at each of these smoothings (default: "
                        f"{DEFAULT_SMOOTHING}, the engine's default; 0: none)")
    parser.add_argument("--seed-share", type=unit_share, default=SEED_SHARE, metavar="S",
                        help="fast_seed_share of the blended row at the query points (default: "
                        f"{SEED_SHARE}; 0: no such row)")
    parser.add_argument("--card-only", action="store_true",
                        help="rewrite the model card of the shipped model from CHECKPOINT (the "
                        "one it was exported from) and the measurements already in "
                        "MODEL_CARD.json; measures and exports nothing")
    parser.add_argument("--measure-only", type=Path, default=None, metavar="MODEL",
                        help="print the validation table of MODEL (.onnx) and write nothing; "
                        "CHECKPOINT gives the data configuration")
    args = parser.parse_args()
    if args.checkpoint is None:
        parser.error("CHECKPOINT is required")
    state = load_checkpoint(args.checkpoint)
    data_config = DataConfig.from_dict(state["data_config"])
    if args.data:
        data_config = DataConfig.from_dict({**data_config.to_dict(),
                                            "data_dir": str(args.data.resolve())})
    settings = tuple((c, k) for c in args.fast_coverage for k in args.fast_smoothing)
    if args.measure_only:
        print_table(measure(args.measure_only, data_config, args.threads, settings,
                            args.seed_share))
        return
    output = MODELS / "default.onnx"
    if args.card_only:
        meta = hsurf.Engine(output, threads=1).metadata
        training = json.loads(meta["hsurf.training"])
        card = json.loads((MODELS / "MODEL_CARD.json").read_text())
        if ((training["patches_seen"], training["steps"]) != (state["patches_seen"], state["step"])
                or card["model_name"] != meta["hsurf.model_name"]):
            parser.error(f"{args.checkpoint} ({state['patches_seen']:,} patches) is not the "
                         f"checkpoint {meta['hsurf.model_name']} was exported from "
                         f"({training['patches_seen']:,} patches), or MODEL_CARD.json is not "
                         "its card")
        write_card(meta, state, card["validation"])
        return
    name = args.name or f"hsurf-p{state['model_config']['patch_size']}-{state['patches_seen']}"
    print(export_checkpoint(args.checkpoint, output, data_dir=args.data, name=name,
                            weights=args.weights))
    results = measure(output, data_config, args.threads, settings, args.seed_share)
    print_table(results)
    results["training_speed"] = training_speed((700, state["model_config"]["patch_size"]),
                                               args.threads,
                                               bf16=bool(state["train_config"].get("bf16")),
                                               model_config=state["model_config"])
    write_card(hsurf.Engine(output, threads=1).metadata, state, results)


def write_card(meta: dict, state: dict, results: dict) -> None:
    """Writes MODEL_CARD.md and MODEL_CARD.json of the shipped model and prints the card."""
    (MODELS / "MODEL_CARD.md").write_text(card_text(meta, state, results))
    (MODELS / "MODEL_CARD.json").write_text(json.dumps(
        {"model_name": meta["hsurf.model_name"], "patches_seen": state["patches_seen"],
         "steps": state["step"], "validation": results}, indent=2, sort_keys=True) + "\n")
    print((MODELS / "MODEL_CARD.md").read_text())


if __name__ == "__main__":
    main()
