"""Socket-level defences of the bundle server: reads that share one deadline, writes that keep a
minimum rate, and closes that do not lose the reply (in the connection's thread, or later in the
accepting thread)."""

from __future__ import annotations

import collections
import io
import math
import socket
import struct
import time

# After an error reply we still swallow this much of whatever the client already sent: closing a
# socket with unread input makes the kernel send RST, which can destroy our reply in flight.
LINGER_BYTES = 256 * 1024
LINGER_S = 0.5
# Refused connections (503) lingering in the accepting thread at once; beyond, the oldest is closed
# now: a flood must not pin file descriptors, and its clients are the ones least owed a clean close.
MAX_LINGERING = 128


def linger_close(sock: socket.socket) -> None:
    """Half-close, then discard a bounded amount of input so our reply is not lost to a RST."""
    try:
        sock.shutdown(socket.SHUT_WR)
        deadline = time.monotonic() + LINGER_S
        budget = LINGER_BYTES
        while budget > 0:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            sock.settimeout(left)
            chunk = sock.recv(min(65536, budget))
            if not chunk:
                break
            budget -= len(chunk)
    except OSError:
        pass


class DeadlineReader(io.RawIOBase):
    """Socket input whose reads share one deadline.

    A plain socket timeout restarts on every byte, so a client trickling one byte every few
    seconds (slowloris) could hold a thread for hours; the deadline bounds the whole request head.
    """

    def __init__(self, sock: socket.socket, idle_timeout: float) -> None:
        self._sock = sock
        self.idle_timeout = idle_timeout
        self.deadline = math.inf

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("request head took too long")
        self._sock.settimeout(min(left, self.idle_timeout))
        return self._sock.recv_into(buffer)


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


class LingeringCloser:
    """Lingering closes for the accepting thread, which must never wait on a client.

    ``add`` takes a socket whose reply is sent and its output half-closed; ``reap`` (called by the
    accepting loop every turn) drains what the client sent meanwhile, without waiting, and closes
    those held for ``LINGER_S``. Only the accepting thread calls ``add`` and ``reap``; ``close_all``
    comes after it has stopped.
    """

    def __init__(self) -> None:
        self._held: collections.deque[tuple[float, socket.socket]] = collections.deque()

    def add(self, sock: socket.socket) -> None:
        self._held.append((time.monotonic() + LINGER_S, sock))
        while len(self._held) > MAX_LINGERING:
            self._close(self._held.popleft()[1])

    def reap(self) -> None:
        now = time.monotonic()
        while self._held and self._held[0][0] <= now:  # in deadline order: added with one delay
            self._close(self._held.popleft()[1])

    def close_all(self) -> None:
        while self._held:
            self._close(self._held.popleft()[1])

    @staticmethod
    def _close(sock: socket.socket) -> None:
        try:
            sock.setblocking(False)
            budget = LINGER_BYTES
            while budget > 0:
                chunk = sock.recv(min(65536, budget))
                if not chunk:
                    break
                budget -= len(chunk)
        except OSError:  # BlockingIOError: nothing more has arrived
            pass
        sock.close()
