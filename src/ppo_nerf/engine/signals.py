"""Stopping a run cleanly on SIGINT (Ctrl-C) and SIGTERM (what a scheduler, `timeout` or `kill`
sends): the first signal asks the loop to stop after the current step, save a checkpoint and exit
with 130 or 143 (exit_codes.py); a second one exits at once, leaving the last checkpoint as it was (every write
is atomic)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Optional

from ppo_nerf import exit_codes

NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


class StopRequests:
    """A context manager that turns the two signals into a flag the training loop reads."""

    def __init__(self, quiet: bool = False):
        self.signum: Optional[int] = None
        """The first signal received, or None."""
        self.quiet = quiet
        self._previous: dict = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> Optional[str]:
        return NAMES.get(self.signum) if self.signum is not None else None

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            print(f"\n{NAMES.get(signum, signum)} again: exiting now; the last checkpoint is intact",
                  file=sys.stderr, flush=True)
            os._exit(exit_codes.BY_SIGNAL[NAMES[signum]])
        self.signum = signum
        if not self.quiet:
            print(f"\n{NAMES.get(signum, signum)}: finishing this step and saving a checkpoint "
                  "(send it again to exit at once)", file=sys.stderr, flush=True)

    def __enter__(self) -> "StopRequests":
        # Handlers can only be installed from the main thread; elsewhere (a library caller's
        # thread) signals keep their default behaviour.
        if threading.current_thread() is threading.main_thread():
            for s in NAMES:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()
