"""The bundle server's listening side: what one client may take (``ServerLimits``), connection
slots taken in the accepting thread before a thread starts (503 beyond), and the Host policy of
the bound address. The HTTP handling is server.py's.
"""

from __future__ import annotations

import os
import socket
import socketserver
import sys
import threading
import traceback
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .hosts import HostPolicy
from .sockets import LingeringCloser

SERVER_NAME = "ppo-nerf"
_BUSY_REPLY = (b"HTTP/1.1 503 Service Unavailable\r\nServer: " + SERVER_NAME.encode()
               + b"\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: 24\r\nRetry-After: 1"
               b"\r\nConnection: close\r\n\r\n503 Service Unavailable\n")


@dataclass(frozen=True)
class ServerLimits:
    """What one client may take of the server, in connections, bytes and time (docs/web.md, "Serving")."""

    max_connections: int = 64
    """Connections served at once; one more gets 503 from the accepting thread, no thread started."""
    max_url_bytes: int = 4096
    """Longest request line (414 beyond); the viewer asks for short paths (its camera is in the fragment)."""
    client_timeout: float = 10.0
    """Seconds for a whole request head, and the longest idle wait between keep-alive requests."""
    connection_timeout: float = 60.0
    """Seconds a connection lives, however busy. Loopback moves an 18 MiB bundle in well under a
    second and a LAN in a few; a keep-alive page just reconnects (it is told before the end)."""
    min_send_rate: float = 16 * 1024
    """Bytes per second a response must keep over each ``rate_window`` (0: no minimum). A client
    that stops reading is cut within two windows; 16 KiB/s is far below any real network."""
    rate_window: float = 4.0
    """Seconds over which the send rate is measured: long enough that a browser's brief pause is not slowness."""

    def __post_init__(self) -> None:
        if self.max_connections < 1 or self.max_url_bytes < 16:
            raise ValueError("max_connections must be >= 1 and max_url_bytes >= 16")
        if min(self.client_timeout, self.connection_timeout, self.rate_window) <= 0 or self.min_send_rate < 0:
            raise ValueError("timeouts and rate_window must be > 0 and min_send_rate >= 0")


class SlottedServer(ThreadingHTTPServer):
    """A threading HTTP server with a slot per served connection, taken before its thread starts."""

    allow_reuse_address = True  # restart right away despite TIME_WAIT sockets
    allow_reuse_port = False  # never share the port with (or steal it from) another process
    daemon_threads = True
    block_on_close = False  # stop() must not wait for clients that are still downloading
    request_queue_size = 128  # the default 5 drops SYNs (1 s retry) when a page opens many at once

    def __init__(self, host: str, port: int, root: Path, handler: type[BaseHTTPRequestHandler], limits: ServerLimits,
                 quiet: bool) -> None:
        self.root = os.path.realpath(root)
        self.limits = limits
        self.quiet = quiet
        self.slots = threading.BoundedSemaphore(limits.max_connections)
        self.active: set[socket.socket] = set()
        self.active_lock = threading.Lock()
        self.refused = LingeringCloser()
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        super().__init__((host, port), handler)
        self.hosts = HostPolicy(host, self.server_address[0], self.server_address[1])

    def server_bind(self) -> None:
        # HTTPServer.server_bind calls socket.getfqdn(), a reverse DNS lookup that can take seconds.
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = self.server_address[:2]

    def process_request(self, request: socket.socket, client_address) -> None:
        # In the accepting thread, without waiting: a flood of connections must not start a
        # thread each (ThreadingMixIn would, and only then wait for the slot).
        if not self.slots.acquire(blocking=False):
            self._refuse(request)
            return
        with self.active_lock:
            self.active.add(request)
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._release(request)
            raise

    def process_request_thread(self, request: socket.socket, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release(request)

    def _release(self, request: socket.socket) -> None:
        with self.active_lock:
            self.active.discard(request)
        self.slots.release()

    def _refuse(self, request: socket.socket) -> None:
        """503 at once; the lingering close is left to ``service_actions`` so accept() never waits."""
        try:
            request.setblocking(False)
            request.send(_BUSY_REPLY)  # a new socket's send buffer has room for these 200 bytes
            request.shutdown(socket.SHUT_WR)
        except OSError:
            self.shutdown_request(request)
            return
        self.refused.add(request)

    def service_actions(self) -> None:
        super().service_actions()  # serve_forever calls this every turn: after each accept, at least every poll
        self.refused.reap()

    def handle_error(self, request, client_address) -> None:
        error = sys.exc_info()[1]
        if isinstance(error, (ConnectionError, TimeoutError)):
            return  # a client that went away is routine, not worth a traceback
        sys.stderr.write(f"{SERVER_NAME}: error serving {client_address[0]}: {error!r}\n")
        if not self.quiet:
            traceback.print_exc()

    def server_close(self) -> None:
        super().server_close()
        self.refused.close_all()
        # Cut open keep-alive connections too, or they would go on being served after stop().
        with self.active_lock:
            for sock in self.active:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
