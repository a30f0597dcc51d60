"""Atomic file writes: a reader (a browser polling a bundle, a benchmark polling a run, a crash
half-way through) sees the old file or the new one, never a torn one.

Every writer of the project's outputs (checkpoints, eval JSON, bench results, web bundles) goes
through here, so what "written safely" means is decided in one place.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import BinaryIO, Callable


def temporary_path(path: Path) -> Path:
    """The hidden sibling a file is written to before it is renamed into place (``.NAME.tmp``):
    hidden, so that a folder listing or a static server never offers a half-written file."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp")


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], durable: bool = True) -> Path:
    """Calls ``write(f)`` on a temporary file beside ``path``, then renames it over ``path``.

    ``durable``: the file is flushed and fsynced before the rename and the folder after it, so a
    power cut or a killed machine leaves the old file or the new one on disk, never an empty one
    (a rename alone is atomic for readers, not for the disk). A failed write removes the temporary
    and leaves ``path`` as it was."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_folder(path.parent)
    return path


def fsync_folder(folder: Path) -> None:
    """Makes a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = True) -> Path:
    return atomic_write(path, lambda f: f.write(data), durable)


def atomic_write_text(path: str | os.PathLike, text: str, durable: bool = True) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), durable)


def write_json(path: str | os.PathLike, data, indent: int = 2, durable: bool = True) -> Path:
    """``data`` as indented JSON with a final newline, written atomically."""
    return atomic_write_text(path, json.dumps(data, indent=indent) + "\n", durable)
