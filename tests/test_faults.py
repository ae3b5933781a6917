"""Faults: Ctrl-C during long runs, and peak memory of a large run under a small budget.

Sharing one Engine between threads is tested in tests/test_concurrency.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import hsurf

from conftest import noisy_sphere

pytest.importorskip("onnx")
from hsurf.testing import constant_normal_model  # noqa: E402

P, M = 64, 16


def _interrupt_after(seconds: float, event: threading.Event | None = None) -> list[float]:
    """Sends SIGINT to this process `seconds` after `event` is set (or after now).

    Returns a list that receives the monotonic time the signal was sent.
    """
    sent: list[float] = []

    def fire() -> None:
        if event is not None and not event.wait(timeout=60):
            return
        time.sleep(seconds)
        sent.append(time.monotonic())
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=fire, daemon=True).start()
    return sent


def test_ctrl_c_in_fast_mode_during_inference(sigint_deliverable):
    points, _ = noisy_sphere(400_000, seed=9)
    engine = hsurf.Engine(constant_normal_model(P, point_normals=M), mode="fast", threads=1,
                          batch_size=64)
    cloud = hsurf.Cloud(points, threads=1)
    started = threading.Event()  # set once seeds are chosen and the first batches are done
    sent = _interrupt_after(0.2, started)
    with pytest.raises(KeyboardInterrupt):
        engine.estimate(cloud, progress=lambda done, total: done > 0 and started.set())
    stopped = time.monotonic()
    assert sent, "the run ended before the interrupt was sent"
    assert stopped - sent[0] < 0.5, f"took {stopped - sent[0]:.2f} s to stop"


def test_ctrl_c_in_fast_mode_during_seed_selection(sigint_deliverable):
    points, _ = noisy_sphere(1_000_000, seed=10)
    engine = hsurf.Engine(constant_normal_model(P, point_normals=M), mode="fast", threads=1)
    cloud = hsurf.Cloud(points, threads=1)
    cloud.knn([0], 1)  # build the KD-tree first: only seed selection is left before inference
    sent = _interrupt_after(0.2)
    with pytest.raises(KeyboardInterrupt):
        engine.estimate(cloud)
    stopped = time.monotonic()
    assert stopped - sent[0] < 0.5, f"took {stopped - sent[0]:.2f} s to stop"


@pytest.mark.parametrize("job", ["smooth_normals", "local_noise"])
def test_ctrl_c_in_standalone_smoothing_and_noise(job, sigint_deliverable):
    points, normals = noisy_sphere(400_000, seed=11)
    cloud = hsurf.Cloud(points, threads=1)
    cloud.knn([0], 1)  # build the KD-tree first
    run = {"smooth_normals": lambda: hsurf.smooth_normals(cloud, normals, k=128),
           "local_noise": lambda: hsurf.local_noise(cloud)}[job]
    sent = _interrupt_after(0.2)
    with pytest.raises(KeyboardInterrupt):
        run()
    stopped = time.monotonic()
    assert sent, "the run ended before the interrupt was sent"
    assert stopped - sent[0] < 0.5, f"took {stopped - sent[0]:.2f} s to stop"
    small = hsurf.Cloud(points[:2000], threads=1)  # the extension still works afterwards
    assert np.isfinite(hsurf.local_noise(small)).all()


@pytest.mark.parametrize("phase", ["support of the indices", "smoothing"])
def test_ctrl_c_with_a_large_smoothing_k(phase, sigint_deliverable):
    """With fast_smoothing = 1024 a point's share of the work is a hundred times k = 8's: the
    checks for Ctrl-C must not be spaced by a fixed number of points (they came 7-10 s late
    in the support of the indices, 3.5 s in smoothing)."""
    n = 400_000 if phase == "support of the indices" else 20_000
    # A solid ball: its k-NN queries are slower than a surface's, as in the report.
    points = np.random.default_rng(14).normal(size=(n, 3))
    cloud = hsurf.Cloud(points, threads=2)
    cloud.knn([0], 1)  # build the KD-tree first
    engine = hsurf.Engine(constant_normal_model(P, point_normals=M), mode="fast", threads=2,
                          fast_smoothing=1024)
    merged = threading.Event()  # smoothing follows the last progress report of the merge
    sent = _interrupt_after(0.3, None if phase == "support of the indices" else merged)
    with pytest.raises(KeyboardInterrupt):
        engine.estimate(cloud, indices=np.arange(0, n, 2),
                        progress=lambda done, total: done == total and merged.set())
    stopped = time.monotonic()
    assert sent, "the run ended before the interrupt was sent"
    assert phase == "smoothing" or not merged.is_set()
    assert stopped - sent[0] < 0.5, f"took {stopped - sent[0]:.2f} s to stop"


@pytest.mark.parametrize("mode", ["per-point", "fast"])
def test_interrupted_engine_stays_usable(mode, sigint_deliverable):
    points, _ = noisy_sphere(300_000, seed=12)
    model = constant_normal_model(P, point_normals=M)
    engine = hsurf.Engine(model, mode=mode, threads=2, batch_size=64)
    small, _ = noisy_sphere(3000, seed=13)
    before = engine.estimate(small)
    started = threading.Event()
    _interrupt_after(0.05, started)
    with pytest.raises(KeyboardInterrupt):
        engine.estimate(points, progress=lambda done, total: started.set())
    np.testing.assert_array_equal(engine.estimate(small), before)
    fresh = hsurf.Engine(model, mode=mode, threads=2, batch_size=64)
    np.testing.assert_array_equal(fresh.estimate(small), before)


# --- peak memory ----------------------------------------------------------------------------

# Runs in a child process: fills an (N, 3) float64 cloud in chunks, measures the unavoidable
# floor (input + the core's float32 copy + KD-tree + float32 output, with ONNX Runtime and the
# model loaded), frees all but the input, then runs Engine.estimate(points) and reads the peak.
# /proc/self/clear_refs "5" resets VmHWM, so each peak covers one phase only.
_CHILD = r"""
import json, sys, time
import numpy as np
import hsurf

n, budget_mb, model_path, threads, mode = (int(sys.argv[1]), float(sys.argv[2]), sys.argv[3],
                                           int(sys.argv[4]), sys.argv[5])
MB = 2.0 ** 20

def status(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024 / MB

def reset_peak():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")

gen = np.random.default_rng(0)
points = np.empty((n, 3))
step = 1 << 20
for start in range(0, n, step):
    m = min(step, n - start)  # a 2 km x 2 km terrain-like slab
    points[start:start + m] = gen.random((m, 3)) * (2000.0, 2000.0, 5.0)
engine = hsurf.Engine(model_path, threads=threads, memory_budget_mb=budget_mb, mode=mode)
engine.estimate(points[:5000])  # ONNX Runtime's first-call allocations belong to the floor

reset_peak()
cloud = hsurf.Cloud(points, threads=threads)
cloud.knn([0], 1)  # builds the KD-tree
output = np.ones((n, 3), dtype=np.float32)
floor = status("VmHWM")
del cloud, output
after_floor = status("VmRSS")

reset_peak()
start = time.monotonic()
normals = engine.estimate(points)
seconds = time.monotonic() - start
peak = status("VmHWM")
print(json.dumps({"floor_mb": floor, "peak_mb": peak, "rss_between_mb": after_floor,
                  "input_mb": points.nbytes / MB, "output_mb": normals.nbytes / MB,
                  "batch": engine.batch_size, "seconds": seconds,
                  "finite": bool(np.isfinite(normals).all())}))
"""


def _peak_memory(tmp_path, n: int, budget_mb: float, mode: str = "per-point",
                 patch_size: int = 8) -> dict[str, float]:
    if os.environ.get("HSURF_SANITIZED"):
        pytest.skip("memory figures are meaningless under AddressSanitizer")
    if not os.path.exists("/proc/self/clear_refs"):
        pytest.skip("needs Linux /proc/self/clear_refs to reset the peak RSS")
    model = tmp_path / "tiny.onnx"
    model.write_bytes(constant_normal_model(patch_size,
                                            point_normals=4 if mode == "fast" else 0))
    result = subprocess.run(
        [sys.executable, "-c", _CHILD, str(n), str(budget_mb), str(model), "2", mode],
        capture_output=True, text=True, timeout=1800,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    print(f"\n{n:,} points, {mode}, budget {budget_mb} MB: " + json.dumps(figures))
    assert figures["finite"]
    return figures


def _check_bounded(figures: dict[str, float], budget_mb: float) -> None:
    # Beyond the floor: one batch (bounded by the budget), ONNX Runtime's arena for it,
    # thread stacks and allocator slack. 32 MB covers the fixed part.
    excess = figures["peak_mb"] - figures["floor_mb"]
    assert excess <= budget_mb + 32, (
        f"peak {figures['peak_mb']:.0f} MB exceeds the floor {figures['floor_mb']:.0f} MB by "
        f"{excess:.0f} MB, more than the {budget_mb} MB budget + 32 MB")


def test_peak_memory_is_floor_plus_budget(tmp_path):
    budget = 16.0
    _check_bounded(_peak_memory(tmp_path, 1_000_000, budget), budget)


@pytest.mark.slow
def test_peak_memory_over_20_million_points(tmp_path):
    budget = 16.0
    figures = _peak_memory(tmp_path, 20_000_000, budget)
    _check_bounded(figures, budget)
    # The floor itself is what it should be: input + float32 copy + output + a KD-tree of
    # well under 20 bytes per point, on top of the interpreter and libraries (< 400 MB).
    n = 20_000_000
    assert figures["floor_mb"] < figures["input_mb"] + (12 + 12 + 20) * n / 2**20 + 400
