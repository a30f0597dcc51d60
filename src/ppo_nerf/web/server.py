"""A small static file server for a web bundle folder (the viewer: index.html, JS modules, weights.bin).

It is meant for localhost viewing while training runs, but it is written as if the port were
reachable by anyone: one event loop (intake.py) holds connections until their request head is
complete, under a deadline, so idle or silent clients take no thread; a bounded number of worker
threads send the replies (exchange.py), at a minimum rate and within the connection's deadline;
requests are parsed with tight bounds, only files under the root are ever opened (paths.py), and
only requests that name this server in their Host are served (hosts.py: DNS rebinding).
Standard library only.
"""

from __future__ import annotations

import os
import socket
import threading
from pathlib import Path

from ppo_nerf.errors import PPONeRFError

from .exchange import SERVER_NAME
from .hosts import HostPolicy
from .intake import Intake, ServerLimits

__all__ = ["BundleServer", "ServerLimits"]

BACKLOG = 128
"""Pending connections the kernel queues: the default 5 drops SYNs (1 s retry) when a page opens many at once."""


def _listen(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port``; OSError (or OverflowError for a port beyond 65535) where it cannot be."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        # restart right away despite TIME_WAIT sockets; never SO_REUSEPORT (sharing or stealing the port)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(BACKLOG)
    except BaseException:
        sock.close()
        raise
    return sock


class BundleServer:
    """Serve a web bundle folder over HTTP (GET and HEAD only), from a daemon thread or the caller's.

    >>> with BundleServer(Path("run/web"), port=0) as server:
    ...     print(server.url)
    """

    def __init__(self, root: Path, host: str = "127.0.0.1", port: int = 7007, *, quiet: bool = True,
                 **limits) -> None:
        """``limits``: fields of ``ServerLimits`` (``max_connections=1``, ``connection_timeout=5``, ...)."""
        root = Path(root)
        if not root.is_dir():
            raise PPONeRFError(f"{root}: no such folder (expected a web bundle with index.html)")
        if not (root / "index.html").is_file():
            raise PPONeRFError(f"{root}: no index.html in this folder (not a web bundle)")
        checked = ServerLimits(**limits)
        try:
            listener = _listen(host, port)
        except (OSError, OverflowError) as error:  # OverflowError: a port outside 0-65535
            reason = getattr(error, "strerror", None) or str(error)
            raise PPONeRFError(f"cannot listen on {host}:{port}: {reason} (pick another --port)") from None
        bound = listener.getsockname()
        self.root = root
        self.host = host
        self.port: int = bound[1]
        shown = f"[{host}]" if ":" in host else host
        self.url: str = f"http://{shown}:{self.port}/"
        self._intake = Intake(listener, os.path.realpath(root), checked, HostPolicy(host, bound[0], self.port), quiet)
        self._thread: threading.Thread | None = None
        self._served = False  # stop() waits for a loop only where one ran
        self._done = threading.Event()
        self._stopped = False
        self._lock = threading.Lock()

    def start(self) -> BundleServer:
        """Serve in a daemon thread; returns self so that ``BundleServer(...).start()`` reads well."""
        with self._lock:
            self._check_running()
            if self._thread is None:
                self._served = True
                self._thread = threading.Thread(target=self._serve, name=f"{SERVER_NAME}-web:{self.port}",
                                                daemon=True)
                self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in the caller's thread until stop() (from another thread) or KeyboardInterrupt."""
        with self._lock:
            self._check_running()
            self._served = True
        self._serve()

    def _check_running(self) -> None:
        if self._stopped:
            raise RuntimeError("BundleServer was stopped; make a new one")

    def _serve(self) -> None:
        try:
            self._intake.run()
        finally:
            self._done.set()

    def stop(self) -> None:
        """Stop serving and release the port; safe to call more than once."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        if self._served:
            self._intake.stop()
            self._done.wait()
        if self._thread is not None:
            self._thread.join()
        self._intake.close()

    def __enter__(self) -> BundleServer:
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()
