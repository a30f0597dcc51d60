"""The bundle server's one event loop (a selector): it accepts connections, holds each one until its
request head is complete, and only then hands it to a worker thread (exchange.py), at most
``max_connections`` of them at once.

A connection that has not sent its request yet (a new one, or a keep-alive one between requests)
holds no thread: 200 clients that connect and say nothing cost 200 sockets, cut at the head
deadline, and a real request still finds a free worker. Refusals (a bad request, a foreign Host,
503 when every worker is busy) are answered here without a thread, and every close lingers here
for a moment, draining what the client sent, so the reply is not lost to a reset.
"""

from __future__ import annotations

import queue
import selectors
import socket
import sys
import threading
import time
from dataclasses import dataclass

from .exchange import SERVER_NAME, Head, parse_head, respond, status_reply
from .hosts import HostPolicy
from .sockets import PacedWriter

LINGER_S = 0.5
"""How long a closing connection is drained before it is closed (closing with unread input sends a RST,
which can destroy the reply in flight)."""
LINGER_BYTES = 256 * 1024
"""At most this much of a closing client's input is drained."""
MAX_LINGERING = 128
"""Closing connections held at once; beyond, the oldest is closed now (a flood must not pin descriptors)."""
TICK_S = 0.05
"""The loop looks at deadlines at least this often."""


@dataclass(frozen=True)
class ServerLimits:
    """What one client may take of the server, in connections, bytes and time (docs/web.md, "Serving")."""

    max_connections: int = 64
    """Requests served at once (worker threads); a complete request beyond gets 503 from the event loop."""
    max_waiting: int = 512
    """Connections held while they send their request (or idle between keep-alive requests), without a
    thread; beyond, the one held longest is closed."""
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
        if self.max_connections < 1 or self.max_waiting < 1 or self.max_url_bytes < 16:
            raise ValueError("max_connections and max_waiting must be >= 1 and max_url_bytes >= 16")
        if min(self.client_timeout, self.connection_timeout, self.rate_window) <= 0 or self.min_send_rate < 0:
            raise ValueError("timeouts and rate_window must be > 0 and min_send_rate >= 0")


@dataclass
class _Waiting:
    """A connection while its request head arrives."""

    addr: str
    ends: float
    """The connection's deadline (``connection_timeout`` after it was accepted)."""
    deadline: float
    """The head's: ``client_timeout`` from when the wait began, never past ``ends``."""
    buf: bytes = b""


def _printable(text: str) -> str:
    """Escape control characters so a request cannot forge or garble log lines."""
    return "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text)


class Intake:
    """The event loop over one listening socket; ``run`` in one thread, ``stop`` and ``close`` from any."""

    def __init__(self, listener: socket.socket, root: str, limits: ServerLimits, hosts: HostPolicy,
                 quiet: bool) -> None:
        self.listener, self.root, self.limits, self.hosts, self.quiet = listener, root, limits, hosts, quiet
        self.selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        for s in (listener, self._wake_r, self._wake_w):
            s.setblocking(False)
            if s is not self._wake_w:
                self.selector.register(s, selectors.EVENT_READ)
        self.heads: dict[socket.socket, _Waiting] = {}  # in arrival order: the first is the one held longest
        self.closing: dict[socket.socket, tuple[float, int]] = {}  # (close at, bytes drained)
        self.slots = threading.BoundedSemaphore(limits.max_connections)
        self.returns: queue.SimpleQueue = queue.SimpleQueue()  # (socket, _Waiting or None) from the workers
        self.active: set[socket.socket] = set()
        self.lock = threading.Lock()
        self.stopping = self.closed = False

    def run(self) -> None:
        """Serve until ``stop``."""
        next_tick = 0.0
        while not self.stopping:
            for key, _ in self.selector.select(TICK_S):
                sock = key.fileobj
                try:
                    if sock is self.listener:
                        self._accept()
                    elif sock is self._wake_r:
                        self._take_returns()
                    elif sock in self.closing:
                        self._drain(sock)
                    elif sock in self.heads:
                        self._read(sock)
                except Exception as error:  # one connection's trouble must not end the loop
                    sys.stderr.write(f"{SERVER_NAME}: error in the event loop: {error!r}\n")
                    if sock in self.heads or sock in self.closing:
                        self._drop(sock)
            if time.monotonic() >= next_tick:
                self._expire()
                next_tick = time.monotonic() + TICK_S

    def _accept(self) -> None:
        for _ in range(64):  # a burst at once, but the loop must go on to the rest
            try:
                sock, addr = self.listener.accept()
            except OSError:  # BlockingIOError: none left; EMFILE and kin: try again next turn
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a head and a small body: two writes
            now, lim = time.monotonic(), self.limits
            self._hold(sock, _Waiting(addr[0], now + lim.connection_timeout,
                                      now + min(lim.client_timeout, lim.connection_timeout)))

    def _hold(self, sock: socket.socket, waiting: _Waiting) -> None:
        self.selector.register(sock, selectors.EVENT_READ)
        self.heads[sock] = waiting
        if len(self.heads) > self.limits.max_waiting:
            self._drop(next(iter(self.heads)))
        if waiting.buf:  # pipelined: the next request may be there already
            self._judge(sock, waiting)

    def _read(self, sock: socket.socket) -> None:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:  # the client left before its request was whole: nobody to answer
            self._drop(sock)
            return
        self.heads[sock].buf += data
        self._judge(sock, self.heads[sock])

    def _judge(self, sock: socket.socket, waiting: _Waiting) -> None:
        """Hand a complete head to a worker, refuse it here, or wait for more."""
        head = parse_head(waiting.buf, self.limits.max_url_bytes, self.hosts)
        if head is None:
            return
        if isinstance(head, Head) and self.slots.acquire(blocking=False):
            self.selector.unregister(sock)
            del self.heads[sock]
            with self.lock:
                self.active.add(sock)
            try:
                threading.Thread(target=self._work, args=(sock, waiting, head), daemon=True,
                                 name=f"{SERVER_NAME}-web-worker").start()
            except RuntimeError:  # no thread to be had: this client is dropped, the slot is not lost
                self.slots.release()
                with self.lock:
                    self.active.discard(sock)
                sock.close()
            return
        if isinstance(head, Head):
            reply, line = status_reply(503, (("Retry-After", "1"),)), ""
        else:
            reply, line = status_reply(head.status, head.headers, body=not head.line.startswith("HEAD ")), head.line
            self.log(waiting.addr, line, head.status)
        try:
            sock.send(reply)  # a few hundred bytes: an idle socket's send buffer has room
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            self._drop(sock)
            return
        del self.heads[sock]
        self._linger(sock)

    def _work(self, sock: socket.socket, waiting: _Waiting, head: Head) -> None:
        """A worker thread: one reply, then the connection goes back to the loop (or is cut)."""
        lim, back = self.limits, None
        try:
            sock.setblocking(True)
            out = PacedWriter(sock, lim.min_send_rate, lim.rate_window)
            out.deadline = waiting.ends
            # Near the connection's deadline, say so: the client must not reuse a connection about to be cut.
            ending = time.monotonic() + lim.client_timeout > waiting.ends
            status, reusable = respond(out, self.root, head, head.close or ending)
            self.log(waiting.addr, head.line, status)
            now = time.monotonic()
            back = _Waiting(waiting.addr, waiting.ends, min(now + lim.client_timeout, waiting.ends),
                            waiting.buf[head.size:]) if reusable else False
        except (ConnectionError, TimeoutError):
            pass  # the client went away or was cut (a reset): nobody to tell
        except Exception as error:
            sys.stderr.write(f"{SERVER_NAME}: error serving {waiting.addr}: {error!r}\n")
        finally:
            with self.lock:
                self.active.discard(sock)
            self.slots.release()  # before the socket is back: its next request must find the slot free
            self._give_back(sock, back)

    def _give_back(self, sock: socket.socket, back: _Waiting | bool | None) -> None:
        """From a worker: ``_Waiting`` to wait for the next request, False to close gently, None to close now."""
        with self.lock:
            if self.closed or back is None:
                sock.close()
                return
            self.returns.put((sock, back))
        try:
            self._wake_w.send(b"x")
        except OSError:  # BlockingIOError: a wake-up is pending already
            pass

    def _take_returns(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass
        while True:
            try:
                sock, back = self.returns.get_nowait()
            except queue.Empty:
                return
            sock.setblocking(False)
            if back is False:
                try:
                    sock.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                self.selector.register(sock, selectors.EVENT_READ)
                self._linger(sock)
            else:
                self._hold(sock, back)

    def _linger(self, sock: socket.socket) -> None:
        """A registered socket whose output is done: drained for ``LINGER_S``, then closed."""
        self.closing[sock] = (time.monotonic() + LINGER_S, 0)
        if len(self.closing) > MAX_LINGERING:
            self._drop(next(iter(self.closing)))

    def _drain(self, sock: socket.socket) -> None:
        until, drained = self.closing[sock]
        try:
            chunk = sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk or drained + len(chunk) >= LINGER_BYTES:
            self._drop(sock)
        else:
            self.closing[sock] = (until, drained + len(chunk))

    def _expire(self) -> None:
        """Close the connections whose head took too long (silently) and those done lingering."""
        now = time.monotonic()
        for sock in [s for s, w in self.heads.items() if w.deadline <= now]:
            self._drop(sock)
        for sock in [s for s, (until, _) in self.closing.items() if until <= now]:
            self._drop(sock)

    def _drop(self, sock) -> None:
        self.heads.pop(sock, None)
        self.closing.pop(sock, None)
        try:
            self.selector.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()

    def log(self, addr: str, line: str, status: int) -> None:
        if not self.quiet:
            sys.stderr.write(f"{addr} {_printable(f'{line[:200]} {status}')[:300]}\n")

    def stop(self) -> None:
        """Ask ``run`` to return (from any thread)."""
        self.stopping = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def close(self) -> None:
        """After ``run`` has returned (or never ran): close every socket, and cut the ones being served."""
        with self.lock:
            self.closed = True
            for sock in self.active:  # or they would go on being served after stop()
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
        while not self.returns.empty():
            self.returns.get_nowait()[0].close()
        for sock in [*self.heads, *self.closing]:
            self._drop(sock)
        self.selector.close()
        for s in (self.listener, self._wake_r, self._wake_w):
            s.close()
