"""The registry of point-cloud formats by file extension (one module per format)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import PointCloudFileError
from . import e57, las, numpy_files, pcd, ply, text, velodyne

Reader = Callable[..., tuple]
Writer = Callable[..., None]


@dataclass(frozen=True)
class Format:
    """One file format: its suffixes, reader, writer and what it can store."""

    name: str
    suffixes: tuple[str, ...]
    reader: Reader | None
    writer: Writer | None
    stores_normals: bool = True
    read_options: tuple[str, ...] = ()
    write_options: tuple[str, ...] = ()
    #: Whether the format cannot store NaN or infinite coordinates.
    finite_only: bool = False
    #: Checks before any work that an output of this path can be written (an optional
    #: package, a codec); raises MissingDependencyError.
    check_writer: Callable[[Path], None] | None = None


FORMATS = (
    Format("text table", (".xyz", ".txt", ".pts", ".csv"), text.read_xyz, text.write_xyz),
    Format("PLY", (".ply",), ply.read_ply, ply.write_ply, write_options=("ascii",)),
    Format("LAS", (".las", ".laz"), las.read_las, las.write_las, write_options=("compress",),
           finite_only=True, check_writer=las.check_laz_backend),
    Format("PCD", (".pcd",), pcd.read_pcd, pcd.write_pcd, write_options=("encoding",)),
    Format("NumPy", (".npy",), numpy_files.read_npy, numpy_files.write_npy),
    Format("E57", (".e57",), e57.read_e57, e57.write_e57, finite_only=True,
           check_writer=e57.check_backend),
    Format("raw float32 scan", (".bin",), velodyne.read_bin, velodyne.write_bin,
           stores_normals=False, read_options=("columns",)),
)
_BY_SUFFIX = {suffix: fmt for fmt in FORMATS for suffix in fmt.suffixes}


def normal_outputs(non_finite: bool = False) -> str:
    """The output extensions that store normals (with `non_finite`, only those that also
    store NaN or infinite coordinates), as a phrase: ``".xyz, .txt, ... or .npy"``."""
    names = [suffix for fmt in FORMATS if fmt.writer is not None and fmt.stores_normals
             and not (non_finite and fmt.finite_only) for suffix in fmt.suffixes]
    return f"{', '.join(names[:-1])} or {names[-1]}"


def suffix_of(path: Path) -> str:
    """The lower-case extension that selects the format (``.las``, ``.ply``, ...)."""
    return path.suffix.lower()


def format_for(path: Path, writing: bool = False, normals: bool = False) -> Format:
    """The format of `path` by extension; PointCloudFileError naming the known ones (with
    `normals`, only the outputs that store normals)."""
    suffix = suffix_of(path)
    fmt = _BY_SUFFIX.get(suffix)
    if fmt is None or (fmt.writer if writing else fmt.reader) is None:
        known = sorted(s for s, f in _BY_SUFFIX.items() if (f.writer if writing else f.reader)
                       and (f.stores_normals or not normals))
        what = "output" if writing else "point-cloud"
        shown = f"'{suffix}'" if suffix else "(none)"
        raise PointCloudFileError(
            f"{path}: unknown {what} extension {shown} (known: {', '.join(known)})"
        )
    return fmt


def reader_for(path: Path) -> Reader:
    return format_for(path).reader  # type: ignore[return-value]


def writer_for(path: Path) -> Writer:
    return format_for(path, writing=True).writer  # type: ignore[return-value]
