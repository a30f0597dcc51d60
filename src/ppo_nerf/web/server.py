"""A small static file server for a web bundle folder (the viewer: index.html, JS modules, weights.bin).

It is meant for localhost viewing while training runs, but it is written as if the port were
reachable by anyone: requests are parsed with tight bounds, only files under the root are ever
opened, only requests that name this server in their Host are served (hosts.py: DNS rebinding),
connections beyond the limit are refused before a thread starts, and a slow or hostile client
holds a connection slot for at most ``connection_timeout``. Standard library only.
"""

from __future__ import annotations

import email.utils
import http.client
import io
import math
import os
import stat
import sys
import threading
import time
from datetime import timezone
from http.server import BaseHTTPRequestHandler
from pathlib import Path

from ppo_nerf.errors import PPONeRFError

from .connections import SERVER_NAME, ServerLimits, SlottedServer
from .paths import content_type, resolve_target, split_target
from .sockets import DeadlineReader, PacedWriter, linger_close

MAX_HEADERS = 64
MAX_HEADER_BYTES = 16 * 1024
CHUNK_BYTES = 256 * 1024
# O_NOFOLLOW: the path was resolved already, so a symlink here means it was swapped in since.
# O_NONBLOCK: opening a FIFO swapped in at that moment must not hang the thread.
_OPEN_FLAGS = (os.O_RDONLY | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOFOLLOW", 0)
               | getattr(os, "O_NONBLOCK", 0))


def _printable(text: str) -> str:
    """Escape control characters so a request cannot forge or garble log lines."""
    return "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text)


class _Reject(Exception):
    """An error reply after which the connection is closed (the rest of the request is not trusted)."""

    def __init__(self, status: int, headers: tuple[tuple[str, str], ...] = ()) -> None:
        super().__init__(status)
        self.status = status
        self.headers = headers


class _Handler(BaseHTTPRequestHandler):
    """GET/HEAD of files under the server's root; everything else is refused early."""

    server: SlottedServer
    protocol_version = "HTTP/1.1"  # keep-alive: a viewer fetches a dozen modules at once
    disable_nagle_algorithm = True  # headers and a small body go out as two writes

    def setup(self) -> None:
        limits = self.server.limits
        self.timeout = limits.client_timeout
        self._deadline = time.monotonic() + limits.connection_timeout  # one for the whole connection
        super().setup()
        self.rfile.close()  # drop makefile()'s reference, or the socket outlives close()
        self._reader = DeadlineReader(self.connection, self.timeout)
        self.rfile = io.BufferedReader(self._reader)
        self.wfile = self._writer = PacedWriter(self.connection, limits.min_send_rate, limits.rate_window)
        self._writer.deadline = self._deadline

    def version_string(self) -> str:
        return SERVER_NAME

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (base-class signature)
        if not self.server.quiet:
            sys.stderr.write(f"{self.client_address[0]} {_printable(format % args)[:300]}\n")

    def log_request(self, code: int | str = "-", size: int | str = "-") -> None:
        self.log_message("%s %s", self.requestline[:200], int(code))

    def handle_one_request(self) -> None:
        self.command, self.requestline, self.request_version = "", "", "HTTP/1.1"
        self.close_connection = True  # until a complete, acceptable request says otherwise
        try:
            try:
                self._reader.deadline = min(time.monotonic() + self.timeout, self._deadline)
                if not self._read_request():
                    return
                self._reader.deadline = math.inf
                self._respond()
            except _Reject as rej:
                self.close_connection = True
                self._send_status(rej.status, rej.headers)
                linger_close(self.connection)
        except (ConnectionError, TimeoutError):
            self.close_connection = True  # the client went away or stalled; nobody to tell

    def _read_request(self) -> bool:
        """Read and check the request line and headers; False when the client sent nothing."""
        limit = self.server.limits.max_url_bytes
        line = self.rfile.readline(limit + 1)
        if line in (b"\r\n", b"\n"):  # RFC 9112 2.2: tolerate a stray CRLF between requests
            line = self.rfile.readline(limit + 1)
        if not line:
            return False
        if len(line) > limit:
            raise _Reject(414)
        if not line.endswith(b"\n"):
            return False  # connection closed mid-line
        self.requestline = line.decode("latin-1").rstrip("\r\n")
        words = self.requestline.split(" ")
        if len(words) != 3:
            raise _Reject(400)
        self.command, self._target, version = words
        if version not in ("HTTP/1.0", "HTTP/1.1"):
            raise _Reject(505 if version.startswith("HTTP/") else 400)
        self.request_version = version
        if self.command not in ("GET", "HEAD"):
            # Refuse before reading the headers or any body: nothing here accepts uploads.
            raise _Reject(405, (("Allow", "GET, HEAD"),))
        self.headers = self._read_headers()
        if "Transfer-Encoding" in self.headers:
            raise _Reject(400)
        for value in self.headers.get_all("Content-Length") or ():
            value = value.strip()
            if not (value.isascii() and value.isdigit()):
                raise _Reject(400)
            if int(value) > 0:
                raise _Reject(413)
        target = split_target(self._target)
        if target is None:
            raise _Reject(400)
        status = self.server.hosts.status(self.headers.get_all("Host") or [], target[0], version == "HTTP/1.1")
        if status != 200:
            raise _Reject(status)
        connection = self.headers.get("Connection", "").lower()
        # Near the connection's deadline, say so: the client must not reuse a connection about to be cut.
        ending = time.monotonic() + self.timeout > self._deadline
        self.close_connection = version == "HTTP/1.0" or "close" in connection or ending
        return True

    def _read_headers(self) -> http.client.HTTPMessage:
        """Header lines, bounded in count and bytes (http.server would allow 100 lines of 64 KiB)."""
        lines: list[bytes] = []
        size = 0
        while True:
            line = self.rfile.readline(MAX_HEADER_BYTES - size + 1)
            size += len(line)
            if size > MAX_HEADER_BYTES:
                raise _Reject(431)
            if not line.endswith(b"\n"):
                raise ConnectionAbortedError("client closed mid-request")
            if line in (b"\r\n", b"\n"):
                break
            lines.append(line)
            if len(lines) > MAX_HEADERS:
                raise _Reject(431)
        return http.client.parse_headers(io.BytesIO(b"".join(lines) + b"\r\n"))

    def _respond(self) -> None:
        status, value = resolve_target(self.server.root, self._target)
        if status == 400:
            raise _Reject(400)
        if status == 301:
            self._send_status(301, (("Location", value),))
        elif status == 404:
            self._send_status(404)
        else:
            self._send_file(value)

    def send_response(self, code: int, message: str | None = None) -> None:
        self._writer.restart()  # each response is paced on its own: idle time before it is not slow reading
        super().send_response(code, message)

    def _send_status(self, status: int, headers: tuple[tuple[str, str], ...] = ()) -> None:
        """A short plain-text reply for anything that is not a file."""
        body = f"{status} {self.responses[status][0]}\n".encode()
        self.send_response(status)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        for name, value in headers:
            self.send_header(name, value)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _send_file(self, path: str) -> None:
        try:
            fd = os.open(path, _OPEN_FLAGS)
        except OSError:  # removed or swapped for a symlink since it was resolved
            self._send_status(404)
            return
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                self._send_status(404)
                return
            # mtime_ns as well as size: a re-export within the same second must still look new.
            etag = f'"{st.st_size:x}-{st.st_mtime_ns:x}"'
            modified = self._modified_since(etag, st.st_mtime)
            self.send_response(200 if modified else 304)
            self.send_header("ETag", etag)
            self.send_header("Last-Modified", email.utils.formatdate(st.st_mtime, usegmt=True))
            # The bundle can be re-exported during training: browsers must revalidate every time.
            self.send_header("Cache-Control", "no-cache")
            self.send_header("X-Content-Type-Options", "nosniff")
            if modified:
                self.send_header("Content-Type", content_type(path))
                self.send_header("Content-Length", str(st.st_size))
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            if modified and self.command == "GET":
                self._copy(f, st.st_size)

    def _modified_since(self, etag: str, mtime: float) -> bool:
        """False when the client's cached copy is current (If-None-Match wins over If-Modified-Since)."""
        match = self.headers.get("If-None-Match")
        if match is not None:
            tags = [t.strip().removeprefix("W/") for t in match.split(",")]
            return not (etag in tags or "*" in tags)
        since = self.headers.get("If-Modified-Since")
        if not since:
            return True
        try:
            when = email.utils.parsedate_to_datetime(since)
        except (TypeError, ValueError, IndexError):
            return True
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        return int(mtime) > when.timestamp()

    def _copy(self, f: io.BufferedReader, size: int) -> None:
        """Stream exactly ``size`` bytes, whatever happens to the file meanwhile."""
        left = size
        while left > 0:
            chunk = f.read(min(CHUNK_BYTES, left))
            if not chunk:
                break
            self.wfile.write(chunk)
            left -= len(chunk)
        if left:
            # The file shrank mid-send (re-exported in place): the framing promised by
            # Content-Length is broken, so the only honest thing left is to end the connection.
            self.close_connection = True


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
        try:
            self._httpd = SlottedServer(host, port, root, _Handler, ServerLimits(**limits), quiet)
        except (OSError, OverflowError) as error:  # OverflowError: a port outside 0-65535
            reason = getattr(error, "strerror", None) or str(error)
            raise PPONeRFError(f"cannot listen on {host}:{port}: {reason} (pick another --port)") from None
        self.root = root
        self.host = host
        self.port: int = self._httpd.server_address[1]
        shown = f"[{host}]" if ":" in host else host
        self.url: str = f"http://{shown}:{self.port}/"
        self._thread: threading.Thread | None = None
        self._served = False  # shutdown() would wait forever on a loop that never ran
        self._stopped = False
        self._lock = threading.Lock()

    def start(self) -> BundleServer:
        """Serve in a daemon thread; returns self so that ``BundleServer(...).start()`` reads well."""
        with self._lock:
            if self._stopped:
                raise RuntimeError("BundleServer was stopped; make a new one")
            if self._thread is None:
                self._served = True
                self._thread = threading.Thread(target=self._httpd.serve_forever, args=(0.1,),
                                                name=f"{SERVER_NAME}-web:{self.port}", daemon=True)
                self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in the caller's thread until stop() (from another thread) or KeyboardInterrupt."""
        with self._lock:
            if self._stopped:
                raise RuntimeError("BundleServer was stopped; make a new one")
            self._served = True
        self._httpd.serve_forever(poll_interval=0.1)

    def stop(self) -> None:
        """Stop serving and release the port; safe to call more than once."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        if self._served:
            self._httpd.shutdown()
        if self._thread is not None:
            self._thread.join()
        self._httpd.server_close()

    def __enter__(self) -> BundleServer:
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()
