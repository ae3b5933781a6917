"""The model shipped inside the package: contract, model card, accuracy on clean shapes."""

from __future__ import annotations

import json

import numpy as np
import pytest

import hsurf
from hsurf.metrics import angle_errors, rmse
from hsurf.models import MODELS_DIR, default_model_path


@pytest.fixture(scope="module", params=["per-point", "fast"])
def engine(request) -> hsurf.Engine:
    """The shipped model in each mode ("fast" needs its point head)."""
    default = hsurf.Engine(threads=2)
    if request.param == "fast" and not default.has_fast_mode:
        pytest.skip("the shipped model has no point head (no fast mode)")
    default.mode = request.param
    return default


@pytest.fixture(scope="module")
def card() -> dict:
    return json.loads((MODELS_DIR / "MODEL_CARD.json").read_text())


def sphere(n: int = 20_000, radius: float = 2.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals * radius, normals


def box(n: int = 30_000, seed: int = 0):
    """Points on the faces of [-1, 1]^3, exact normals, and each point's distance to an edge."""
    rng = np.random.default_rng(seed)
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    points = rng.uniform(-1, 1, (n, 3))
    rows = np.arange(n)
    points[rows, axis] = sign
    normals = np.zeros((n, 3))
    normals[rows, axis] = sign
    in_face = np.abs(points).copy()
    in_face[rows, axis] = 0.0
    return points, normals, 1.0 - in_face.max(axis=1)


def test_shipped_model_satisfies_the_contract(engine):
    assert default_model_path().is_file()
    meta = engine.metadata
    assert meta["hsurf.format"] == "1"
    assert int(meta["hsurf.patch_size"]) == engine.patch_size >= 32
    config = json.loads(meta["hsurf.config"])
    assert config["patch_size"] == engine.patch_size
    out = engine.run_patches(np.zeros((2, engine.patch_size, 3), np.float32) + 0.01)
    assert out.shape == (2, 3) and np.isfinite(out).all()


def test_shipped_model_is_trained_and_matches_its_card(engine, card):
    meta = engine.metadata
    training = json.loads(meta["hsurf.training"])
    assert training["patches_seen"] > 0 and training["steps"] > 0
    assert card["model_name"] == meta["hsurf.model_name"]
    assert card["patches_seen"] == training["patches_seen"]
    assert card["steps"] == training["steps"]
    text = (MODELS_DIR / "MODEL_CARD.md").read_text()
    assert meta["hsurf.model_name"] in text and f"{training['patches_seen']:,}" in text
    # The card's table has the model and PCA at k = 32, 64, 128 in every column.
    table = card["validation"]["rmse"]
    assert {"hsurf", "PCA k=32", "PCA k=64", "PCA k=128"} <= set(table)
    for row in table.values():
        assert {"clean", "noise_1.2%", "striped", "average"} <= set(row)
    if engine.has_fast_mode:  # fast mode and PCA scored on every point of each cloud as well
        every_point = card["validation"]["rmse_every_point"]
        assert {"hsurf fast", "PCA k=32", "PCA k=64", "PCA k=128"} <= set(every_point)
        for row in every_point.values():
            assert {"clean", "noise_1.2%", "striped", "average"} <= set(row)
        assert f"{every_point['hsurf fast']['average']:.2f}" in text


def test_clean_sphere(engine):
    points, normals = sphere()
    queries = np.random.default_rng(1).choice(len(points), 300, replace=False)
    err = angle_errors(engine.estimate(points, indices=queries), normals[queries])
    assert rmse(err) < 2.0 and err.max() < 5.0, (rmse(err), err.max())


def test_clean_box_away_from_edges(engine):
    points, normals, edge_distance = box()
    inner = np.flatnonzero(edge_distance > 0.3)
    queries = np.random.default_rng(2).choice(inner, 300, replace=False)
    err = angle_errors(engine.estimate(points, indices=queries), normals[queries])
    assert rmse(err) < 2.0 and err.max() < 5.0, (rmse(err), err.max())


def test_deterministic_across_runs_and_thread_counts(engine):
    points, _ = sphere(n=5000, seed=3)
    queries = np.arange(0, 5000, 25)
    first = engine.estimate(points, indices=queries)
    np.testing.assert_array_equal(engine.estimate(points, indices=queries), first)
    single = hsurf.Engine(threads=1, mode=engine.mode).estimate(points, indices=queries)
    np.testing.assert_array_equal(single, first)


def test_fast_mode_of_the_shipped_model_is_the_default_on_whole_clouds():
    engine = hsurf.Engine(threads=2)
    if not engine.has_fast_mode:
        pytest.skip("the shipped model has no point head (no fast mode)")
    assert engine.mode == "fast"  # mode="auto"
    points, normals, edge_distance = box(n=20_000, seed=4)
    fast = engine.estimate(points)
    inner = edge_distance > 0.3
    err = angle_errors(fast[inner], normals[inner])
    assert rmse(err) < 3.0, rmse(err)
