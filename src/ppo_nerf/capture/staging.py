"""The output folder of ``process-data``: all of it or nothing.

Everything is written into a hidden temporary sibling (``.NAME.XXXX.tmp`` beside ``NAME``), which
is renamed to ``NAME`` only when it is complete. A failure, a bad input found late or Ctrl-C
removes the sibling and leaves ``NAME`` as it was: absent, or the folder it was before (with
``overwrite``, an existing folder is replaced only at that final rename).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ppo_nerf.errors import PPONeRFError
from ppo_nerf.files import fsync_folder


def check_output(output: Path, overwrite: bool, inputs: tuple[Path, ...] = ()) -> None:
    """PPONeRFError where ``output`` is a file, a folder that holds something (without ``overwrite``),
    or would, replaced, take an input with it."""
    output = Path(output)
    if output.exists() and not output.is_dir():
        raise PPONeRFError(f"{output}: exists and is not a folder; pick another --output")
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        raise PPONeRFError(f"{output}: already exists and is not empty; pick another --output or pass --overwrite "
                           f"to replace it")
    out = output.resolve()
    for given in inputs:
        src = Path(given).resolve()
        if src == out or out in src.parents:
            raise PPONeRFError(f"{output}: is (or holds) the input {given}; pick another --output")


@contextlib.contextmanager
def staged_folder(output: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yields a new empty temporary sibling of ``output``; on a clean exit it becomes ``output`` (the old
    folder, with ``overwrite``, removed after the rename); on an exception it is removed, as are the
    parent folders this call made."""
    output = Path(output)
    made = _make_parents(output.parent)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{output.name}.", suffix=".tmp", dir=output.parent))
    except OSError as e:
        _remove_empty(made)
        raise PPONeRFError(f"{output.parent}: cannot write there ({e.strerror or e})") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would become the output's mode
        yield tmp
        check_output(output, overwrite)  # again: something may have appeared there meanwhile
        old = None
        if output.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{output.name}.", suffix=".old", dir=output.parent))
            os.replace(output, old / output.name)
        try:
            os.replace(tmp, output)
        except BaseException:
            if old is not None:
                os.replace(old / output.name, output)
                old.rmdir()
            raise
        fsync_folder(output.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(made)
        raise


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _make_parents(folder: Path) -> list[Path]:
    """Creates ``folder`` and its missing parents; returns the ones it made, deepest first."""
    missing = []
    p = folder.absolute()
    while not p.exists():
        missing.append(p)
        p = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PPONeRFError(f"{folder}: cannot create the folder ({e.strerror or e})") from None
    return missing


def _remove_empty(folders: list[Path]) -> None:
    for f in folders:
        try:
            f.rmdir()
        except OSError:
            return
