"""Outputs that appear whole or not at all, and never replace a file by accident.

Every file LTR2 writes (routes, bags and their meta files, checkpoints, results) follows one
rule: the content is written to a temporary file in the destination's own folder (same file
system, so the final ``os.replace`` is atomic) and renamed into place only once complete. A
crash, a kill or an exception leaves the earlier output untouched; the partial file keeps
its temporary name (``.NAME.partial``, hidden beside the destination) so it can still be
inspected, and the next attempt replaces it.

An existing destination is replaced only when the caller passes ``overwrite=True`` (the
``--overwrite`` flag); :func:`check_output` is the check at the door, before any work
starts, and names the flag in its message.

Pure Python: no ROS, no numpy.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class OutputError(ValueError):
    """An output path that cannot or must not be written; the message is one line for the user."""


def partial_path(path: str | os.PathLike[str]) -> Path:
    """The temporary name of ``path`` while it is written: ``.NAME.partial`` in the same folder."""
    p = Path(path)
    return p.with_name(f".{p.name}.partial")


def check_output(path: str | os.PathLike[str], *, overwrite: bool = False, flag: str = "--overwrite",
                 what: str = "output", directory: bool = False) -> Path:
    """Refuse an output path before any work starts; returns it as a ``Path``.

    Refused: a parent that is missing or not a folder, a destination of the wrong kind (a
    folder where a file is written or the reverse), an existing destination without
    ``overwrite`` (the message names ``flag``), and a parent folder that cannot be written.
    """
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise OutputError(f"{what} {p}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{what} {p}: {parent} is not a folder")
    if p.exists() or p.is_symlink():
        if directory and not p.is_dir():
            raise OutputError(f"{what} {p}: exists and is not a folder")
        if not directory and p.is_dir():
            raise OutputError(f"{what} {p}: is a folder, expected a file path")
        if not overwrite and not (directory and p.is_dir() and not any(p.iterdir())):
            raise OutputError(f"{what} {p} already exists ({flag} replaces it)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: folder {parent} is not writable")
    return p


def replace_into_place(tmp: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Rename the finished ``tmp`` onto ``path`` (atomic on one file system) and sync the folder."""
    dst = Path(path)
    os.replace(tmp, dst)
    _fsync_dir(dst.parent)
    return dst


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, overwrite: bool = False, flag: str = "--overwrite",
                what: str = "output") -> Iterator[Path]:
    """Yield the temporary path to write ``path`` through; renamed into place when the block ends cleanly.

    On an exception (``KeyboardInterrupt`` included) the destination is untouched and the
    partial file is removed. The caller writes the temporary path completely (and closes it)
    inside the block.
    """
    dst = check_output(path, overwrite=overwrite, flag=flag, what=what)
    tmp = partial_path(dst)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if not tmp.exists():
        raise OutputError(f"{what} {dst}: nothing was written")
    replace_into_place(tmp, dst)


def write_bytes(path: str | os.PathLike[str], data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (fsynced before the rename)."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str, *, overwrite: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_json(path: str | os.PathLike[str], obj: Any, *, overwrite: bool = True, indent: int | None = 2,
               default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (a reader never sees half a document)."""
    return write_text(path, json.dumps(obj, indent=indent, default=default) + "\n", overwrite=overwrite)


def file_digest(path: str | os.PathLike[str], *, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (hex); what derived caches record to know they are stale."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
