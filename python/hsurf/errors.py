"""Exception classes raised by hsurf (the native core raises these same classes)."""

from __future__ import annotations

__all__ = [
    "HsurfError",
    "InputError",
    "ModelError",
    "RuntimeNotAvailable",
    "InferenceError",
    "PointCloudFileError",
    "MissingDependencyError",
]


class HsurfError(Exception):
    """Base class of every error hsurf raises on purpose."""


class InputError(HsurfError, ValueError):
    """Points, indices or options that cannot be processed (shape, dtype, NaN, range, size)."""


class ModelError(HsurfError, ValueError):
    """A model file that is missing, not ONNX, truncated, or breaks the hsurf model contract."""


class RuntimeNotAvailable(HsurfError, ImportError):  # noqa: N818 (reads as a state)
    """ONNX Runtime is not installed, too old, or lacks a requested execution provider."""


class InferenceError(HsurfError, RuntimeError):
    """ONNX Runtime failed while running a model that had loaded correctly."""


class PointCloudFileError(HsurfError, OSError):
    """A point-cloud file that cannot be read or written (missing, truncated, malformed)."""


class MissingDependencyError(HsurfError, ImportError):
    """An optional package that a feature needs is not installed (the message names the
    package and the extra that installs it, e.g. ``pip install 'hsurf[train]'``)."""


def first_line(exc: BaseException) -> str:
    """The first line of `exc`'s message (a library's rest is often debugging context), or
    its class name when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def require(module: str, extra: str, feature: str) -> None:
    """Raises MissingDependencyError unless `module` can be imported."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise MissingDependencyError(
            f"{feature} needs {module}: pip install 'hsurf[{extra}]' (or pip install {module})"
        )
