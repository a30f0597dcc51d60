"""The bundle server's writes: each response must keep a minimum rate and ends at the
connection's deadline, so a client that reads slowly (or not at all) cannot hold a worker."""

from __future__ import annotations

import io
import math
import socket
import struct
import time


class PacedWriter(io.RawIOBase):
    """Socket output that must keep a minimum rate and ends at a deadline.

    ``sendall``'s timeout bounds each call, so a client that takes one chunk every few seconds
    could hold a connection slot for as long as a large file lasts. Here every ``window`` seconds
    of a response must carry ``min_rate * window`` bytes, and nothing is sent after ``deadline``;
    otherwise the connection is cut: ``TimeoutError``, and the close that follows resets it, so
    the kernel does not go on feeding the same client the megabytes already in its send buffer.
    ``restart()`` begins a response, so idle time before it is not counted.
    """

    def __init__(self, sock: socket.socket, min_rate: float, window: float) -> None:
        self._sock = sock
        self.min_rate = min_rate
        self.window = window
        self.deadline = math.inf
        self.restart()

    def writable(self) -> bool:
        return True

    def restart(self) -> None:
        self._since, self._sent = time.monotonic(), 0

    def write(self, data) -> int:
        with memoryview(data) as view, view.cast("B") as left:
            while left:
                now = time.monotonic()
                if now >= self.deadline:
                    self._cut("connection deadline passed")
                if now - self._since >= self.window:
                    if self._sent < self.min_rate * (now - self._since):
                        self._cut("client reads too slowly")
                    self._since, self._sent = now, 0
                # 1 ms at least: a timeout of 0 would make the socket non-blocking (BlockingIOError).
                self._sock.settimeout(max(min(self.deadline, self._since + self.window) - now, 1e-3))
                try:
                    n = self._sock.send(left)
                except TimeoutError:
                    continue  # the window (or the deadline) is over: judged at the top
                self._sent += n
                left = left[n:]
            return view.nbytes

    def _cut(self, reason: str) -> None:
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close = RST
        except OSError:
            pass
        raise TimeoutError(reason)
