"""Socket-level defences of the bundle server: reads that share one deadline, and a close that
does not lose the reply."""

from __future__ import annotations

import io
import math
import socket
import time

# After an error reply we still swallow this much of whatever the client already sent: closing a
# socket with unread input makes the kernel send RST, which can destroy our reply in flight.
LINGER_BYTES = 256 * 1024
LINGER_S = 0.5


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
