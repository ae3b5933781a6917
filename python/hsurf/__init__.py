"""hsurf: learned normal estimation for 3D point clouds (HSurf-Net) on a native engine."""

from .cloud import Cloud, extract_patches
from .engine import DEFAULT_MEMORY_BUDGET_MB, Engine, estimate_normals, runtime_info
from .errors import (
    HsurfError,
    InferenceError,
    InputError,
    MissingDependencyError,
    ModelError,
    PointCloudFileError,
    RuntimeNotAvailable,
)
from .io import read, write
from .orient import orient_normals
from .pca import pca_normals
from .smoothing import local_noise, smooth_normals
from .trajectory import Trajectory

__version__ = "0.1.0"

__all__ = [
    "Cloud",
    "DEFAULT_MEMORY_BUDGET_MB",
    "Engine",
    "HsurfError",
    "InferenceError",
    "InputError",
    "MissingDependencyError",
    "ModelError",
    "PointCloudFileError",
    "RuntimeNotAvailable",
    "Trajectory",
    "estimate_normals",
    "extract_patches",
    "local_noise",
    "orient_normals",
    "pca_normals",
    "read",
    "runtime_info",
    "smooth_normals",
    "write",
]
