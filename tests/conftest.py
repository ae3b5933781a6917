"""Shared fixtures: where the real data lives, and tiny contract models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

#: ../shared/data beside the repository (present in CI, absent in a user's clone).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """Path under ../shared/data; skips the calling test with a clear reason when absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (it lives in ../shared/data)")
    return path


@pytest.fixture(scope="session")
def pca_model_bytes():
    """Factory: a contract model returning (0, 0, 1) in the patch frame for patch size P."""
    pytest.importorskip("onnx")
    from hsurf.testing import constant_normal_model

    cache: dict[int, bytes] = {}

    def make(patch_size: int) -> bytes:
        if patch_size not in cache:
            cache[patch_size] = constant_normal_model(patch_size)
        return cache[patch_size]

    return make


@pytest.fixture(scope="session")
def fast_model():
    """A contract model with a point head: patch size 64, M = 16 (tests of fast mode)."""
    pytest.importorskip("onnx")
    from hsurf.testing import constant_normal_model

    return constant_normal_model(64, point_normals=16)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def noisy_sphere(n: int, seed: int = 0, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """n points on the unit sphere (float64) and their exact outward normals (float32)."""
    gen = np.random.default_rng(seed)
    v = gen.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * (1.0 + noise * gen.normal(size=(n, 1))), v.astype(np.float32)


@pytest.fixture
def sigint_deliverable():
    """Python's own SIGINT handler, with SIGINT unblocked in this (main) thread.

    A test run started in a background job (`nohup ... &`) has SIGINT ignored, and Python
    then installs no KeyboardInterrupt handler; a blocked SIGINT has the same effect. The
    tests check how hsurf reacts to Ctrl-C, so they start from the state a user's program
    is in.
    """
    import signal
    import warnings

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    if signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []):
        warnings.warn("SIGINT was blocked in the main thread before this test; unblocked",
                      stacklevel=1)
        try:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
        except KeyboardInterrupt:  # one was pending: delivered now, before the test
            pass
    yield
    signal.signal(signal.SIGINT, previous)
