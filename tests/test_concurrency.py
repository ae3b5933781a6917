"""One Engine (and one Cloud) shared by several Python threads gives the sequential results."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import pytest

import hsurf

from conftest import noisy_sphere

pytest.importorskip("onnx")
from hsurf.testing import constant_normal_model  # noqa: E402

P, M = 32, 8
THREADS = 4


@pytest.fixture(scope="module")
def engines():
    return {
        "per-point": hsurf.Engine(constant_normal_model(P), threads=2, batch_size=97),
        "fast": hsurf.Engine(constant_normal_model(P, point_normals=M), threads=2,
                             batch_size=53, mode="fast"),
    }


def _jobs(seed: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """A different cloud and index selection (some with repeats, one with none) per thread."""
    gen = np.random.default_rng(seed)
    jobs = []
    for i in range(THREADS):
        points, _ = noisy_sphere(3000 + 500 * i, seed=seed * 10 + i, noise=0.02)
        indices = None if i == 0 else gen.integers(0, len(points), size=400 + 100 * i)
        jobs.append((points, indices))
    return jobs


def _run_together(work: list[Callable[[], object]]) -> list[object]:
    """Runs the callables on one thread each, started together; re-raises the first error."""
    barrier = threading.Barrier(len(work))
    results: list[object] = [None] * len(work)
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            barrier.wait()
            results[i] = work[i]()
        except BaseException as exc:  # reported to the main thread
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(work))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
        assert not t.is_alive(), "a thread did not finish (deadlock?)"
    if errors:
        raise errors[0]
    return results


@pytest.mark.parametrize("mode", ["per-point", "fast"])
def test_shared_engine_matches_sequential_calls(engines, mode):
    engine = engines[mode]
    for round_ in range(2):
        jobs = _jobs(seed=round_ + (7 if mode == "fast" else 0))
        sequential = [engine.estimate(points, indices=idx) for points, idx in jobs]
        together = _run_together([
            (lambda p=points, i=idx: engine.estimate(p, indices=i)) for points, idx in jobs
        ])
        for a, b in zip(sequential, together, strict=True):
            np.testing.assert_array_equal(a, b)


def test_shared_cloud_built_lazily_by_concurrent_calls(engines):
    points, _ = noisy_sphere(6000, seed=21, noise=0.01)
    selections = [np.arange(k, 6000, 5) for k in range(THREADS)]
    reference_cloud = hsurf.Cloud(points)
    expected = [engines["per-point"].estimate(reference_cloud, indices=s) for s in selections]
    expected_knn = reference_cloud.knn(selections[1], 12)
    expected_patches = reference_cloud.patches(selections[2], P)
    expected_fast = engines["fast"].estimate(reference_cloud, indices=selections[3])

    cloud = hsurf.Cloud(points)  # its KD-tree is built by whichever call comes first
    work = [(lambda s=s: engines["per-point"].estimate(cloud, indices=s)) for s in selections]
    work += [lambda: cloud.knn(selections[1], 12), lambda: cloud.patches(selections[2], P),
             lambda: engines["fast"].estimate(cloud, indices=selections[3])]
    results = _run_together(work)
    for a, b in zip(expected, results[:THREADS], strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(expected_knn, results[THREADS], strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(expected_patches, results[THREADS + 1], strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(expected_fast, results[THREADS + 2])


def test_an_error_in_one_thread_leaves_the_others_alone(engines):
    engine = engines["per-point"]
    points, _ = noisy_sphere(4000, seed=31)
    expected = engine.estimate(points)
    outcomes: list[object] = []

    def bad_indices() -> None:
        try:
            engine.estimate(points, indices=[0, 10**9])
        except hsurf.InputError as exc:
            outcomes.append(exc)

    def failing_progress() -> None:
        def stop(done: int, total: int) -> None:
            raise RuntimeError("stop")

        try:
            engine.estimate(points, progress=stop)
        except RuntimeError as exc:
            outcomes.append(exc)

    results = _run_together([lambda: engine.estimate(points), bad_indices, failing_progress,
                             lambda: engine.estimate(points)])
    np.testing.assert_array_equal(results[0], expected)
    np.testing.assert_array_equal(results[3], expected)
    assert sorted(type(e).__name__ for e in outcomes) == ["InputError", "RuntimeError"]


def test_progress_callbacks_stay_with_their_call(engines):
    engine = engines["per-point"]
    clouds = [noisy_sphere(2000 + 1000 * i, seed=40 + i)[0] for i in range(THREADS)]
    seen: list[list[tuple[int, int]]] = [[] for _ in range(THREADS)]

    def work(i: int) -> Callable[[], object]:
        return lambda: engine.estimate(clouds[i], progress=lambda d, t: seen[i].append((d, t)))

    _run_together([work(i) for i in range(THREADS)])
    for i in range(THREADS):
        n = len(clouds[i])
        assert seen[i] and seen[i][-1] == (n, n)
        assert all(t == n for _, t in seen[i])
