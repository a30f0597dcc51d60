"""The project's C++ fast paths, built on first use: one ``Extension`` per source file.

Each is JIT-built with ``torch.utils.cpp_extension.load`` and cached in torch's extensions dir under
a name hashed from its source, its path, the flags and the torch version (``build_name``), so each
checkout builds once and two checkouts never rebuild each other's copy (~30 s the first time).
A build that fails never breaks a run: ``load()`` returns None, ``error`` says why, and the caller
takes its torch path. ``PPO_NERF_NO_CPP=1`` turns every extension off.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import threading
import time
from typing import Any, Optional

import torch

logger = logging.getLogger(__name__)

STALE_LOCK_SECONDS = 300.0
"""A build lock older than this is taken for one left by a killed process (a build takes 30-90 s)."""


def build_name(stem: str, sources: list[str], flags: list[str]) -> str:
    """The extension's module name: ``ppo_nerf_<stem>_`` and a hash of its sources, flags and torch version.

    torch caches a build by name only; one fixed name made two checkouts with different sources
    overwrite (and rebuild) each other's copy, and could even load a stale one; the sources' paths
    are hashed as well (see below)."""
    h = hashlib.sha256()
    for path in sources:
        # the path too: torch's ninja file names the sources by path, so two checkouts with the
        # same sources under one name rebuilt each other's copy (30-90 s) whenever they alternated
        h.update(os.path.abspath(path).encode() + b"\0")
        with open(path, "rb") as f:
            h.update(f.read())
    h.update("\0".join(flags + [torch.__version__]).encode())
    if "-march=native" in flags:  # the binary fits this CPU only: a home shared with another machine
        h.update(cpu_signature().encode())
    return f"ppo_nerf_{stem}_{h.hexdigest()[:16]}"


def cpu_signature() -> str:
    """This CPU's model and instruction-set flags (Linux), or the platform's processor string."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "Features"))]
        return "".join(sorted(set(lines)))
    except OSError:
        import platform

        return platform.processor()


def clear_stale_lock(name: str) -> None:
    """Remove the build folder's ``lock`` where it is older than ``STALE_LOCK_SECONDS``.

    torch takes that lock on every load of the extension, a cached build included, and waits for
    as long as the file exists: a process killed (SIGKILL, a timeout) while it held the lock left
    every later process waiting forever."""
    try:
        from torch.utils.cpp_extension import _get_build_directory

        lock = os.path.join(_get_build_directory(name, verbose=False), "lock")
        age = time.time() - os.path.getmtime(lock)
    except Exception:  # no lock (the usual case), or a torch without this helper
        return
    if age > STALE_LOCK_SECONDS:
        logger.warning("removing a stale C++ build lock %s (%.0f s old)", lock, age)
        try:
            os.remove(lock)
        except OSError:
            pass


class Extension:
    """One C++ source, built and loaded at most once per process (thread-safe)."""

    def __init__(self, stem: str, source: str, extra_flags: tuple[str, ...] = ()):
        self.stem = stem
        """Short name: the build's name prefix and the log's."""
        self.source = source
        """Path of the .cpp file."""
        self.extra_flags = list(extra_flags)
        """Compiler flags beyond ``-O3 -std=c++17`` (and ``-fopenmp`` where torch has OpenMP)."""
        self.module: Any = None
        self.tried = False
        self.error: Optional[str] = None
        """Why the extension is unavailable (None if it loaded or was never tried)."""
        self._lock = threading.Lock()

    def load(self, verbose: bool = False) -> Any:
        """The compiled module, or None where it cannot be built (reason: ``self.error``)."""
        with self._lock:
            if self.tried:
                return self.module
            self.tried = True
            if os.environ.get("PPO_NERF_NO_CPP", "") not in ("", "0"):
                self.error = "disabled by PPO_NERF_NO_CPP"
                return None
            compiler = os.environ.get("CXX", "c++")
            if shutil.which(compiler) is None:
                self.error = f"no C++ compiler ({compiler!r} not on PATH)"
                logger.warning("%s: %s; using the torch path", self.stem, self.error)
                return None
            try:
                from torch.utils.cpp_extension import load, verify_ninja_availability

                verify_ninja_availability()
                flags = ["-O3", "-std=c++17", *self.extra_flags]
                if torch.backends.openmp.is_available():
                    flags.append("-fopenmp")
                ldflags = ["-fopenmp"] if "-fopenmp" in flags else []
                name = build_name(self.stem, [self.source], flags + ldflags)
                clear_stale_lock(name)
                self.module = load(name=name, sources=[self.source], extra_cflags=flags, extra_ldflags=ldflags,
                                   verbose=verbose)
            except Exception as exc:  # a build failure must never break training
                self.module = None
                msg = str(exc).strip()
                self.error = f"{type(exc).__name__}: {msg.splitlines()[-1] if msg else ''}"
                logger.warning("%s: C++ extension unavailable (%s); using the torch path", self.stem, self.error)
            return self.module
