"""One HTTP exchange of the bundle server: a request head checked from the bytes the intake
(intake.py) collected, and the reply a worker thread sends for it (a file, 301, 304 or 404).

Parsing is a pure function of the buffered bytes, so the intake can call it after every read
without a thread: ``parse_head`` says "not yet", refuses (``Reject``: the intake answers and
closes) or returns a ``Head`` that names this server and may be served.
"""

from __future__ import annotations

import email.utils
import http.client
import io
import os
import stat
from dataclasses import dataclass
from datetime import timezone
from http import HTTPStatus

from .hosts import HostPolicy
from .paths import content_type, resolve_target, split_target
from .sockets import PacedWriter

SERVER_NAME = "ppo-nerf"
MAX_HEADERS = 64
MAX_HEADER_BYTES = 16 * 1024
CHUNK_BYTES = 256 * 1024
# O_NOFOLLOW: the path was resolved already, so a symlink here means it was swapped in since.
# O_NONBLOCK: opening a FIFO swapped in at that moment must not hang the thread.
_OPEN_FLAGS = (os.O_RDONLY | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOFOLLOW", 0)
               | getattr(os, "O_NONBLOCK", 0))


@dataclass(frozen=True)
class Reject:
    """An error reply after which the connection is closed (the rest of the request is not trusted)."""

    status: int
    headers: tuple[tuple[str, str], ...] = ()
    line: str = ""
    """The request line, for the access log (empty where there was none)."""


@dataclass(frozen=True)
class Head:
    """A complete, acceptable GET or HEAD."""

    method: str
    target: str
    line: str
    headers: http.client.HTTPMessage
    close: bool
    """The client asked to close (HTTP/1.0 or ``Connection: close``)."""
    size: int
    """Bytes of the buffer the head took: what follows is the next (pipelined) request."""


def parse_head(buf: bytes, max_url_bytes: int, hosts: HostPolicy) -> Head | Reject | None:
    """The request at the start of ``buf``; None while it is incomplete (more bytes may make it whole).

    The request line is judged as soon as it is complete: a method other than GET/HEAD is refused
    before any header or body is read, a line over ``max_url_bytes`` even before it ends.
    """
    start = 2 if buf.startswith(b"\r\n") else 1 if buf.startswith(b"\n") else 0  # RFC 9112 2.2: a stray CRLF
    eol = buf.find(b"\n", start)
    if (eol < 0 and len(buf) - start > max_url_bytes) or eol + 1 - start > max_url_bytes:
        return Reject(414)
    if eol < 0:
        return None
    line = buf[start:eol + 1].decode("latin-1").rstrip("\r\n")
    words = line.split(" ")
    if len(words) != 3:
        return Reject(400, line=line)
    method, target, version = words
    if version not in ("HTTP/1.0", "HTTP/1.1"):
        return Reject(505 if version.startswith("HTTP/") else 400, line=line)
    if method not in ("GET", "HEAD"):
        return Reject(405, (("Allow", "GET, HEAD"),), line)
    ends = [i for i in (buf.find(b"\n\r\n", eol), buf.find(b"\n\n", eol)) if i >= 0]
    if not ends:
        return Reject(431, line=line) if len(buf) - eol > MAX_HEADER_BYTES else None
    end = min(ends)
    block = buf[eol + 1:end + 1]
    if len(block) > MAX_HEADER_BYTES or block.count(b"\n") > MAX_HEADERS:
        return Reject(431, line=line)
    headers = http.client.parse_headers(io.BytesIO(block + b"\r\n"))
    status = _refusal(headers, target, version, hosts)
    if status:
        return Reject(status, line=line)
    close = version == "HTTP/1.0" or "close" in headers.get("Connection", "").lower()
    return Head(method, target, line, headers, close, end + (3 if buf[end + 1:end + 2] == b"\r" else 2))


def _refusal(headers: http.client.HTTPMessage, target: str, version: str, hosts: HostPolicy) -> int:
    """The status that refuses a well-formed head (a body, a bad target, a foreign Host), else 0."""
    if "Transfer-Encoding" in headers:
        return 400
    for value in headers.get_all("Content-Length") or ():
        value = value.strip()
        if not (value.isascii() and value.isdigit()):
            return 400
        if int(value) > 0:
            return 413
    split = split_target(target)
    if split is None:
        return 400
    status = hosts.status(headers.get_all("Host") or [], split[0], version == "HTTP/1.1")
    return 0 if status == 200 else status


def reply_head(status: int, headers: list[tuple[str, str]], close: bool) -> bytes:
    """A response's status line and headers, Server and Date first."""
    lines = [f"HTTP/1.1 {status} {HTTPStatus(status).phrase}", f"Server: {SERVER_NAME}",
             f"Date: {email.utils.formatdate(usegmt=True)}"]
    lines += [f"{k}: {v}" for k, v in headers] + (["Connection: close"] if close else [])
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")


def status_reply(status: int, headers: tuple[tuple[str, str], ...] = (), close: bool = True,
                 body: bool = True) -> bytes:
    """A short plain-text reply for anything that is not a file."""
    text = f"{status} {HTTPStatus(status).phrase}\n".encode()
    head = reply_head(status, [("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(text))),
                               ("X-Content-Type-Options", "nosniff"), *headers], close)
    return head + (text if body else b"")


def respond(out: PacedWriter, root: str, head: Head, close: bool) -> tuple[int, bool]:
    """Send the reply to ``head`` (``close``: say the connection ends); ``(status, still reusable)``."""
    status, value = resolve_target(root, head.target)
    if status == 400:
        out.write(status_reply(400, body=head.method != "HEAD"))
        return 400, False
    if status in (301, 404):
        extra = (("Location", value),) if status == 301 else ()
        out.write(status_reply(status, extra, close, head.method != "HEAD"))
        return status, not close
    try:
        fd = os.open(value, _OPEN_FLAGS)
    except OSError:  # removed or swapped for a symlink since it was resolved
        out.write(status_reply(404, (), close, head.method != "HEAD"))
        return 404, not close
    with os.fdopen(fd, "rb") as f:
        return _send_file(out, f, value, head, close)


def _send_file(out: PacedWriter, f: io.BufferedReader, path: str, head: Head, close: bool) -> tuple[int, bool]:
    st = os.fstat(f.fileno())
    if not stat.S_ISREG(st.st_mode):
        out.write(status_reply(404, (), close, head.method != "HEAD"))
        return 404, not close
    # mtime_ns as well as size: a re-export within the same second must still look new.
    etag = f'"{st.st_size:x}-{st.st_mtime_ns:x}"'
    modified = _modified_since(head.headers, etag, st.st_mtime)
    # The bundle can be re-exported during training: browsers must revalidate every time.
    headers = [("ETag", etag), ("Last-Modified", email.utils.formatdate(st.st_mtime, usegmt=True)),
               ("Cache-Control", "no-cache"), ("X-Content-Type-Options", "nosniff")]
    if modified:
        headers += [("Content-Type", content_type(path)), ("Content-Length", str(st.st_size))]
    out.write(reply_head(200 if modified else 304, headers, close))
    left = st.st_size if modified and head.method == "GET" else 0
    while left > 0:
        chunk = f.read(min(CHUNK_BYTES, left))
        if not chunk:
            # The file shrank mid-send (re-exported in place): the framing promised by
            # Content-Length is broken, so the only honest thing left is to end the connection.
            return 200, False
        out.write(chunk)
        left -= len(chunk)
    return (200 if modified else 304), not close


def _modified_since(headers: http.client.HTTPMessage, etag: str, mtime: float) -> bool:
    """False when the client's cached copy is current (If-None-Match wins over If-Modified-Since)."""
    match = headers.get("If-None-Match")
    if match is not None:
        tags = [t.strip().removeprefix("W/") for t in match.split(",")]
        return not (etag in tags or "*" in tags)
    since = headers.get("If-Modified-Since")
    if not since:
        return True
    try:
        when = email.utils.parsedate_to_datetime(since)
    except (TypeError, ValueError, IndexError):
        return True
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return int(mtime) > when.timestamp()
