"""The model card written by export/make_default_model.py: what it reports from a run."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from hsurf.training.dataset import VARIANTS, DataConfig  # noqa: E402
from hsurf.training.train import TrainConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS_DIR = ROOT / "python" / "hsurf" / "models"


@pytest.fixture(scope="module")
def card_module():
    spec = importlib.util.spec_from_file_location(
        "make_default_model", ROOT / "export" / "make_default_model.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _record(patches: int, shift: float) -> dict:
    """A validation record whose weight-average figures differ from the last step's."""
    record = {"kind": "validation", "patches_seen": patches, "patch_size": 64}
    for i, variant in enumerate(VARIANTS):
        for key in ("", "points:", "points_merged:"):
            record[key + variant] = 10.0 + i
            record["average:" + key + variant] = 5.0 + i + shift
        record["pca_patch:" + variant] = 20.0 + i
    record["average"] = 10.0 + np.mean(range(len(VARIANTS)))
    return record


def _inputs(weights: str, hardware_seconds: dict | None):
    meta = {"hsurf.model_name": "card-test",
            "hsurf.config": json.dumps({"patch_size": 64, "knn": 16, "point_head": 1}),
            "hsurf.training": json.dumps({"weights": weights,
                                          "average": {"ema_decay": 0.999, "since_step": 7}})}
    state = {"train_config": TrainConfig().to_dict(), "data_config": DataConfig().to_dict(),
             "model_config": {"patch_size": 64, "point_head": 1},
             "data_description": {"real_shapes": ["cube100k"], "synthetic": "a generator",
                                  "corruption": {"noise_levels": [0.0, 0.012],
                                                 "density_weights": [0.5, 0.5, 0.0]}},
             "step": 100, "patches_seen": 3200, "wall_seconds": 7200.0,
             "hardware": "CPU B, 2 threads",
             "history": [_record(1600, 0.0), _record(3200, 0.25)]}
    if hardware_seconds is not None:
        state["hardware_seconds"] = hardware_seconds
    card = json.loads((MODELS_DIR / "MODEL_CARD.json").read_text())
    return meta, state, card["validation"]


def test_card_reports_the_validation_of_the_shipped_weights(card_module):
    meta, state, results = _inputs("average", {"CPU A, 2 threads": 5400.0})
    text = card_module.card_text(meta, state, {**results, "machine": "CPU Z"})
    mean = 5.25 + np.mean(range(len(VARIANTS)))  # the last record's weight-average figures
    assert "the weight average" in text
    row = " | ".join(f"{5.25 + i:.2f}" for i in range(len(VARIANTS)))
    assert f"| seed normal | {row} | {mean:.2f} |" in text
    assert "| PCA axis of the patch (reference) | 20.00 |" in text
    # Time per machine, and what the checkpoint could not attribute.
    assert ("synthetic shapes from a generator and the real shapes cube100k (a share 0.25 "
            "of the training clouds); Gaussian noise of 0, 1.2 % of the bounding-box") in text
    assert f"Speed in this measurement ({results['threads']} thread(s) of CPU Z;" in text
    assert "2.00 h: 1.50 h on CPU A, 2 threads; 0.50 h before the run recorded" in text


def test_card_of_last_step_weights_and_an_old_checkpoint(card_module):
    meta, state, results = _inputs("latest", None)
    text = card_module.card_text(meta, state, results)
    assert "the last step" in text and "| seed normal | 10.00 | 11.00 |" in text
    assert "names only the machine of its last session, CPU B, 2 threads" in text


def test_tables_list_hsurf_rows_then_pca_by_k(card_module):
    table = {name: dict.fromkeys([*VARIANTS, "average"], 1.0)
             for name in ("PCA k=128", "PCA k=32", "hsurf fast", "PCA k=64", "hsurf")}
    rows = [line.split("|")[1].strip()
            for line in card_module._markdown_table(table).splitlines()[2:]]
    assert rows == ["hsurf", "hsurf fast", "PCA k=32", "PCA k=64", "PCA k=128"]


def test_card_describes_the_rows_asked_at_the_query_points(card_module):
    meta, state, results = _inputs("average", None)
    earlier = {method: row for method, row in results["rmse"].items()
               if "(indices)" not in method}  # the rows of a card measured before them
    plain = card_module.card_text(meta, state, {**results, "seed_share": 0.0, "rmse": earlier})
    assert "` (indices)`" not in plain and "`, seed share" not in plain
    base = {**earlier["hsurf fast"]}
    rows = {"hsurf fast (indices)": {k: v * 0.5 for k, v in base.items()},
            "hsurf fast (indices), seed share 0.25": {k: v * 0.25 for k, v in base.items()}}
    measured = {**results, "seed_share": 0.25, "rmse": {**earlier, **rows}}
    text = card_module.card_text(meta, state, measured)
    assert "` (indices)`: fast mode asked for the queries only (`indices`)" in text
    assert "`, seed share 0.25`: the same with `fast_seed_share=0.25`" in text
    pca128 = results["rmse"]["PCA k=128"]["average"]
    for name, row in rows.items():
        assert f"| {name} | {row['clean']:.2f} |" in text
        ratio = row["average"] / pca128
        assert f"- `{name}`: " in text and f"average = {ratio:.3f}." in text
