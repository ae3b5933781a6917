"""Atomic file output: write to a temporary file beside the target, rename on success."""

from __future__ import annotations

import contextlib
import glob
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ..errors import PointCloudFileError


def _umask() -> int:
    """The process umask (read from /proc where possible, so no other thread sees it change)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Bytes of the target's name kept in a temporary name (file systems allow 255 in all).
_NAME_BYTES = 200


def temporary_prefix(name: str) -> str:
    """``.NAME.``, the start of the temporary names beside a file called NAME; a long NAME is
    cut to its first 200 bytes, so that the temporary name stays a valid file name."""
    while len(os.fsencode(name)) > _NAME_BYTES:
        name = name[:-1]
    return f".{name}."


def remove_stale_temporaries(folder: Path, name: str) -> None:
    """Removes the temporary files that :func:`atomic_output` writes of `folder`/`name` left
    behind when their process was killed (SIGKILL, a power cut) before it could remove them.
    Only for a target that no other process is writing."""
    suffix = Path(name).suffix
    for stale in Path(folder).glob(f"{glob.escape(temporary_prefix(name))}*.tmp{suffix}"):
        stale.unlink(missing_ok=True)


def no_folder(path: Path, folder: Path) -> PointCloudFileError:
    """The error for an output `path` whose `folder` is missing or is a file."""
    what = "is a file, not a folder" if folder.exists() else "does not exist"
    return PointCloudFileError(f"{path}: the output folder {folder} {what}")


def _through_links(path: Path) -> Path:
    """The file a symbolic link at `path` names (so that writing replaces it, not the link,
    as editors and cp do); `path` itself otherwise."""
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def check_replaceable(path: Path) -> None:
    """Refuses a `path` holding something other than a regular file: the rename that ends an
    atomic write would replace a folder, device or pipe (a root process can replace
    /dev/null)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # nothing there (or unreachable: creating the file names the problem)
    if stat.S_ISDIR(mode):
        raise PointCloudFileError(f"{path}: is a folder, not a file name")
    if not stat.S_ISREG(mode):
        raise PointCloudFileError(
            f"{path}: is not a regular file (a device, pipe or socket); output is written to "
            "a temporary file and renamed over its target, so give a file name")


def check_destination(path: str | os.PathLike[str]) -> None:
    """Checks before any work that a file can be written at `path`: its folder exists and a
    file can be created in it, and `path` is not a folder, device or pipe. Raises
    PointCloudFileError."""
    path = _through_links(Path(path))
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise no_folder(path, folder)
    check_replaceable(path)
    try:  # a folder this process may not write to (whatever the permission bits say)
        with tempfile.NamedTemporaryFile(prefix=temporary_prefix(path.name), dir=folder):
            pass
    except OSError as exc:
        raise PointCloudFileError(f"{path}: cannot create a file in {folder}: {exc}") from exc


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yields a temporary path in the target's folder; it replaces `path` only on success.

    On any exception (KeyboardInterrupt included) the temporary file is removed and `path` is
    left as it was. The temporary name keeps the target's suffix (writers choose by it). The
    result gets the permissions of a newly created file (0666 less the umask). A symbolic
    link at `path` is followed: the file it names is replaced, and the link stays.
    """
    path = _through_links(Path(path))
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise no_folder(path, folder)
    check_replaceable(path)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=temporary_prefix(path.name),
                                        suffix=f".tmp{path.suffix}", dir=folder)
    except OSError as exc:
        raise PointCloudFileError(f"{path}: cannot create a file in {folder}: {exc}") from exc
    tmp = Path(tmp_name)
    try:
        os.close(fd)
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except PointCloudFileError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise PointCloudFileError(f"{path}: writing failed: {exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
