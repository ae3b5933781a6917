"""Type stubs of the native module hsurf._engine (see cpp/bindings/module.cpp)."""

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

def load_runtime(library_path: str) -> str: ...
def runtime_loaded() -> bool: ...
def runtime_version() -> str: ...
def header_api_version() -> int: ...
def available_providers() -> list[str]: ...

class Cloud:
    def __init__(self, points: npt.NDArray[np.floating], threads: int = 1) -> None: ...
    @property
    def size(self) -> int: ...
    @property
    def origin(self) -> list[float]: ...
    def knn(
        self, queries: npt.NDArray[np.int64], k: int, threads: int = 1
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]: ...
    def patches(
        self,
        queries: npt.NDArray[np.int64],
        patch_size: int,
        return_neighbors: bool = False,
        threads: int = 1,
    ) -> tuple[npt.NDArray[np.generic], ...]: ...
    def smooth_normals(
        self,
        normals: npt.NDArray[np.float32],
        queries: npt.NDArray[np.int64] | None = None,
        neighbors: int = 64,
        angle_scale: float = 0.1,
        threads: int = 1,
        fit: str = "linear",
        min_neighbors: int = 0,
    ) -> npt.NDArray[np.float32]: ...
    def local_noise(
        self,
        queries: npt.NDArray[np.int64] | None = None,
        threads: int = 1,
    ) -> npt.NDArray[np.float32]: ...

class Model:
    @staticmethod
    def from_file(path: str | bytes, threads: int = 1, device: str = "cpu") -> Model: ...
    @staticmethod
    def from_bytes(data: bytes, threads: int = 1, device: str = "cpu") -> Model: ...
    @property
    def patch_size(self) -> int: ...
    @property
    def point_normals(self) -> int: ...
    @property
    def metadata(self) -> dict[str, str]: ...
    @property
    def threads(self) -> int: ...
    @property
    def device(self) -> str: ...
    def run(self, patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]: ...

class Engine:
    def __init__(
        self, model: Model, threads: int = 1, batch_size: int = 0, memory_budget: int = ...
    ) -> None: ...
    @property
    def batch_size(self) -> int: ...
    @property
    def model(self) -> Model: ...
    def estimate(
        self,
        cloud: Cloud,
        queries: npt.NDArray[np.int64] | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> npt.NDArray[np.float32]: ...
    def estimate_fast(
        self,
        cloud: Cloud,
        queries: npt.NDArray[np.int64] | None = None,
        progress: Callable[[int, int], None] | None = None,
        coverage: int = 1,
        reach_fraction: float = 1.0,
        smoothing: int = 0,
        smoothing_angle_scale: float = 0.1,
        smoothing_fit: str = "linear",
        smoothing_min: int = 0,
    ) -> npt.NDArray[np.float32]: ...
