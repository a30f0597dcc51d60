"""The web bundle server: right bytes and types, nothing outside the root, bounded by every client."""

import os
import select
import socket
import struct
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from ppo_nerf.errors import PPONeRFError
from ppo_nerf.web.hosts import HostPolicy, parse_authority
from ppo_nerf.web.paths import resolve_target
from ppo_nerf.web.server import BundleServer

SECRET = b"TOP-SECRET-7f3a9c21-outside-root"
HIDDEN = b"HIDDEN-SECRET-2b81e0d4-dotfile"
INDEX = b"<!doctype html><title>viewer</title><script type=module src=app.js></script>"
APP_JS = b"export const answer = 42;\n"
WEIGHTS = os.urandom(3 * 1024 * 1024)


@pytest.fixture
def bundle(tmp_path) -> Path:
    """tmp_path/bundle is the root; tmp_path/secret.txt lies outside it, reachable only by symlinks."""
    root = tmp_path / "bundle"
    (root / "sub").mkdir(parents=True)
    (root / "index.html").write_bytes(INDEX)
    (root / "app.js").write_bytes(APP_JS)
    (root / "style.css").write_bytes(b"body{margin:0}")
    (root / "manifest.json").write_bytes(b'{"version": 1}')
    (root / "weights.bin").write_bytes(WEIGHTS)
    (root / "notes.xyz").write_bytes(b"?")
    (root / "sub" / "index.html").write_bytes(b"<p>sub index</p>")
    (root / "sub" / "data.txt").write_bytes(b"sub data")
    (root / ".secret").write_bytes(HIDDEN)
    (tmp_path / "secret.txt").write_bytes(SECRET)
    (root / "link.txt").symlink_to(tmp_path / "secret.txt")
    (root / "outdir").symlink_to(tmp_path, target_is_directory=True)
    (root / "inlink.js").symlink_to(root / "app.js")
    return root


@pytest.fixture
def server(bundle):
    srv = BundleServer(bundle, port=0).start()
    yield srv
    srv.stop()


def raw(port: int, data: bytes, timeout: float = 5.0) -> bytes:
    """Send bytes exactly as given (no client-side path normalisation) and read until the server closes."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        chunks = []
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            chunks.append(chunk)
    return b"".join(chunks)


def status_of(response: bytes) -> int:
    return int(response.split(b"\r\n", 1)[0].split()[1])


def header(response: bytes, name: str) -> str | None:
    head = response.split(b"\r\n\r\n", 1)[0].decode("latin-1")
    for line in head.split("\r\n")[1:]:
        key, _, value = line.partition(":")
        if key.strip().lower() == name.lower():
            return value.strip()
    return None


def body_of(response: bytes) -> bytes:
    return response.split(b"\r\n\r\n", 1)[1]


def get(port: int, target: str, method: str = "GET", extra: str = "", host: str | None = None) -> bytes:
    """One request on its own connection; Host is ``127.0.0.1:port`` unless ``host`` says otherwise."""
    host = f"127.0.0.1:{port}" if host is None else host
    return raw(port, f"{method} {target} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n".encode())


def one_response(s: socket.socket) -> bytes:
    """Exactly one response (head and Content-Length bytes) from a keep-alive connection."""
    data = b""
    while b"\r\n\r\n" not in data or len(body_of(data)) < int(header(data, "Content-Length")):
        chunk = s.recv(65536)
        assert chunk, data
        data += chunk
    return data


def fetch(url: str) -> tuple[int, dict, bytes]:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, dict(r.headers), r.read()


# --- serving ---------------------------------------------------------------------------------


def test_index_and_headers(server):
    status, headers, body = fetch(server.url)
    assert status == 200 and body == INDEX
    assert headers["Content-Type"] == "text/html; charset=utf-8"
    assert headers["Content-Length"] == str(len(INDEX))
    assert headers["X-Content-Type-Options"] == "nosniff"
    assert headers["Cache-Control"] == "no-cache"
    assert "Last-Modified" in headers
    assert headers["Server"] == "ppo-nerf"  # no Python version advertised


def test_url_and_port(server):
    assert server.port > 0
    assert server.url == f"http://127.0.0.1:{server.port}/"


@pytest.mark.parametrize("path, ctype", [
    ("app.js", "text/javascript"),  # browsers refuse ES modules with any non-JavaScript type
    ("style.css", "text/css"),
    ("manifest.json", "application/json"),
    ("weights.bin", "application/octet-stream"),
    ("sub/data.txt", "text/plain"),
    ("notes.xyz", "application/octet-stream"),
])
def test_content_types(server, path, ctype):
    _, headers, _ = fetch(server.url + path)
    assert headers["Content-Type"].split(";")[0] == ctype


def test_weights_bytes_identical(server):
    status, headers, body = fetch(server.url + "weights.bin")
    assert status == 200
    assert headers["Content-Length"] == str(len(WEIGHTS))
    assert body == WEIGHTS


def test_query_and_fragment_ignored(server):
    assert fetch(server.url + "weights.bin?v=3")[2] == WEIGHTS
    assert body_of(get(server.port, "/app.js?x=1#frag")) == APP_JS


def test_head_has_length_and_no_body(server):
    response = get(server.port, "/weights.bin", method="HEAD")
    assert status_of(response) == 200
    assert header(response, "Content-Length") == str(len(WEIGHTS))
    assert body_of(response) == b""


def test_subfolder_index_and_redirect(server):
    assert fetch(server.url + "sub/")[2] == b"<p>sub index</p>"
    response = get(server.port, "/sub")
    assert status_of(response) == 301
    assert header(response, "Location") == "/sub/"


def test_symlink_inside_root_is_served(server):
    assert fetch(server.url + "inlink.js")[2] == APP_JS


def test_not_modified(server):
    first = get(server.port, "/app.js")
    etag = header(first, "ETag")
    again = get(server.port, "/app.js", extra=f"If-None-Match: {etag}\r\n")
    assert status_of(again) == 304 and body_of(again) == b""
    since = header(first, "Last-Modified")
    assert status_of(get(server.port, "/app.js", extra=f"If-Modified-Since: {since}\r\n")) == 304


def test_keep_alive_serves_several_requests(server):
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(b"GET /app.js HTTP/1.1\r\nHost: localhost\r\n\r\n"
                  b"GET /manifest.json HTTP/1.1\r\nHost: localhost\r\n\r\n")
        data = b""
        while data.count(b"HTTP/1.1 200") < 2 or not data.endswith(b'{"version": 1}'):
            chunk = s.recv(65536)
            assert chunk, data
            data += chunk
    assert APP_JS in data


# --- nothing outside the root ----------------------------------------------------------------


@pytest.mark.parametrize("target", [
    "/../secret.txt",
    "/%2e%2e/secret.txt",
    "/%2E%2E/secret.txt",
    "/..%2fsecret.txt",
    "/..%2Fsecret.txt",
    "/sub/..%2f..%2fsecret.txt",
    "/sub/../../secret.txt",
    "/%252e%252e/secret.txt",  # double-encoded: decoded once it is the literal name "%2e%2e"
    "/..\\secret.txt",
    "/..%5csecret.txt",
    "//etc/passwd",
    "/etc/passwd",
    "/%2fetc%2fpasswd",
    "http://127.0.0.1/../secret.txt",
    "http://127.0.0.1/%2e%2e/secret.txt",
    "/%00",
    "/index.html%00.txt",
    "/%zz",
    "/%c0%ae%c0%ae/secret.txt",  # overlong UTF-8 dots
    "secret.txt",
    "*",
    "/link.txt",  # symlink to ../secret.txt
    "/outdir/secret.txt",  # symlinked folder leading outside
    "/.secret",
    "/%2esecret",
    "/sub/.././.secret",
])
def test_no_escape(server, target):
    response = get(server.port, target)
    assert SECRET not in response and HIDDEN not in response
    assert b"root:" not in response
    assert status_of(response) in (400, 403, 404)


def test_resolve_target_stays_inside(bundle):
    root = os.path.realpath(bundle)
    assert resolve_target(root, "/") == (200, os.path.join(root, "index.html"))
    assert resolve_target(root, "/%2e%2e/secret.txt")[0] == 404
    assert resolve_target(root, "/%252e%252e/secret.txt")[0] == 404
    assert resolve_target(root, "/a%00b")[0] == 400


# --- refusing what is not a plain GET --------------------------------------------------------


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "OPTIONS", "PATCH", "TRACE", "CONNECT", "BREW"])
def test_other_methods_405(server, method):
    target = "127.0.0.1:80" if method == "CONNECT" else "/index.html"
    response = raw(server.port,
                   f"{method} {target} HTTP/1.1\r\nHost: localhost\r\nContent-Length: 5\r\n\r\nhello".encode())
    assert status_of(response) == 405
    assert header(response, "Allow") == "GET, HEAD"
    assert header(response, "Connection") == "close"


def test_large_post_body_not_read(server):
    """A huge upload is refused at once: the reply arrives although the body is never sent in full."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(b"POST /upload HTTP/1.1\r\nHost: localhost\r\nContent-Length: 1000000000\r\n\r\n" + b"x" * 1000)
        assert status_of(s.recv(4096)) == 405


def test_oversize_url_414(server):
    response = raw(server.port, b"GET /" + b"a" * 10_000 + b" HTTP/1.1\r\nHost: localhost\r\n\r\n")
    assert status_of(response) == 414


def test_url_just_under_limit_is_fine(server):
    target = "/index.html?" + "a" * 3000
    assert status_of(get(server.port, target)) == 200


def test_too_many_headers(server):
    headers = "".join(f"X-H{i}: v\r\n" for i in range(200))
    assert status_of(get(server.port, "/", extra=headers)) in (400, 431)


def test_header_bytes_too_large(server):
    assert status_of(get(server.port, "/", extra=f"X-Big: {'b' * 20_000}\r\n")) in (400, 431)


def test_get_with_body_refused(server):
    response = raw(server.port, b"GET / HTTP/1.1\r\nHost: localhost\r\nContent-Length: 11\r\n\r\nhello world")
    assert status_of(response) in (400, 413)
    response = raw(server.port,
                   b"GET / HTTP/1.1\r\nHost: localhost\r\nTransfer-Encoding: chunked\r\n\r\n5\r\nhello\r\n0\r\n\r\n")
    assert status_of(response) in (400, 413)


@pytest.mark.parametrize("request_line", [b"GET /\r\n", b"GET / HTTP/1.1 extra\r\n", b"GET / FTP/1.0\r\n"])
def test_malformed_request_line(server, request_line):
    assert status_of(raw(server.port, request_line + b"\r\n")) in (400, 505)


# --- only requests that name this server (DNS rebinding) -------------------------------------

# "{port}" is the server's port, "{other}" another one.
ALLOWED_HOSTS = ["127.0.0.1:{port}", "localhost:{port}", "LocalHost:{port}", "localhost", "127.0.0.1",
                 "[::1]:{port}", "[::1]", "[0:0:0:0:0:0:0:1]:{port}", "localhost:"]
FOREIGN_HOSTS = ["evil.example:{port}", "evil.example", "localhost:{other}", "127.0.0.1:{other}", "[::1]:{other}",
                 "localhost.evil.example:{port}", "localhost.:{port}", "127.0.0.2:{port}", "0.0.0.0:{port}",
                 "192.0.2.7:{port}"]
MALFORMED_HOSTS = ["", "localhost:abc", "localhost:99999", "[::1", "[::1]x", "::1", "user@localhost:{port}",
                   "localhost:{port}, evil.example", "ev il.example", "%6cocalhost"]


def _host_status(port: int, host: str) -> tuple[int, bytes]:
    response = get(port, "/", host=host.format(port=port, other=port % 65535 + 1))
    return status_of(response), response


@pytest.mark.parametrize("host", ALLOWED_HOSTS)
def test_own_host_is_served(server, host):
    status, response = _host_status(server.port, host)
    assert status == 200 and body_of(response) == INDEX


@pytest.mark.parametrize("host", FOREIGN_HOSTS)
def test_foreign_host_403(server, host):
    status, response = _host_status(server.port, host)
    assert status == 403 and INDEX not in response


@pytest.mark.parametrize("host", MALFORMED_HOSTS)
def test_malformed_host_400(server, host):
    status, response = _host_status(server.port, host)
    assert status == 400 and INDEX not in response


def test_missing_or_repeated_host(server):
    assert status_of(raw(server.port, b"GET / HTTP/1.1\r\nConnection: close\r\n\r\n")) == 400  # RFC 9112 3.2
    assert status_of(raw(server.port, b"GET / HTTP/1.0\r\n\r\n")) == 200  # HTTP/1.0 need not send one
    twice = f"Host: 127.0.0.1:{server.port}\r\n"
    assert status_of(get(server.port, "/", extra=twice)) == 400


def test_absolute_form_target_counts_as_host(server):
    port = server.port
    assert status_of(get(port, f"http://evil.example:{port}/")) == 403
    assert status_of(raw(port, f"GET http://evil.example:{port}/ HTTP/1.0\r\n\r\n".encode())) == 403
    response = get(port, f"http://localhost:{port}/app.js", host="evil.example")  # RFC 9112 3.2.2: Host ignored
    assert status_of(response) == 200 and body_of(response) == APP_JS
    assert status_of(get(port, f"http://user@localhost:{port}/")) == 400


def test_ipv6_loopback_bind(bundle):
    try:
        srv = BundleServer(bundle, host="::1", port=0).start()
    except PPONeRFError:
        pytest.skip("no IPv6 loopback here")
    with srv, socket.create_connection(("::1", srv.port), timeout=5) as s:
        s.sendall(f"GET / HTTP/1.1\r\nHost: [::1]:{srv.port}\r\nConnection: close\r\n\r\n".encode())
        assert status_of(s.recv(4096)) == 200
        assert srv.url == f"http://[::1]:{srv.port}/"


def test_host_policy_of_binds():
    """Policy only (no socket): loopback binds answer to loopback names; wider binds to IP literals and this machine."""
    loopback = HostPolicy("localhost", "127.0.0.1", 7007)
    assert loopback.allows("localhost", 7007) and loopback.allows("::1", None) and loopback.allows("127.0.0.1", 7007)
    assert not loopback.allows("192.0.2.7", 7007) and not loopback.allows(socket.gethostname().lower(), 7007)
    wide = HostPolicy("0.0.0.0", "0.0.0.0", 7007)
    assert wide.allows("192.0.2.7", 7007) and wide.allows("2001:db8::7", 7007) and wide.allows("localhost", None)
    assert wide.allows(socket.gethostname().lower(), 7007)
    assert not wide.allows("192.0.2.7", 7008) and not wide.allows("evil.example", 7007)
    lan = HostPolicy("192.0.2.7", "192.0.2.7", 7007)
    assert lan.allows("192.0.2.7", 7007) and lan.allows("localhost", 7007) and not lan.allows("evil.example", 7007)
    assert parse_authority("[::1]:80") == ("::1", 80) and parse_authority("LOCALHOST") == ("localhost", None)
    assert parse_authority("::1") is None and parse_authority("a:0") is None


# --- many clients, slow clients, clients that leave ------------------------------------------


def test_concurrent_load(server):
    targets = ["", "weights.bin"] * 100

    def one(target: str) -> bool:
        status, _, body = fetch(server.url + target)
        return status == 200 and body == (WEIGHTS if target else INDEX)

    start = time.monotonic()
    with ThreadPoolExecutor(max_workers=32) as pool:
        results = list(pool.map(one, targets))
    assert all(results) and len(results) == 200
    assert time.monotonic() - start < 15
    assert fetch(server.url)[2] == INDEX


def test_idle_client_does_not_block_others(server):
    idle = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(5)]
    try:
        start = time.monotonic()
        for _ in range(5):
            assert fetch(server.url + "app.js")[2] == APP_JS
        assert time.monotonic() - start < 2
    finally:
        for s in idle:
            s.close()


def test_idle_and_trickling_clients_are_cut_off(bundle):
    with BundleServer(bundle, port=0, client_timeout=0.5) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=3) as s:
            start = time.monotonic()
            assert s.recv(1024) == b""  # silent client: closed after the timeout
            assert time.monotonic() - start < 2.5
        with socket.create_connection(("127.0.0.1", server.port), timeout=0.1) as s:
            # Slowloris: one byte every 0.1 s never trips a per-read timeout, only the request deadline.
            s.sendall(b"GET / HTTP/1.1\r\n")
            start, closed = time.monotonic(), False
            while time.monotonic() - start < 4 and not closed:
                try:
                    s.send(b"X")
                    closed = s.recv(1024) == b""
                except socket.timeout:
                    pass
                except OSError:
                    closed = True
            assert closed and time.monotonic() - start < 3


def hog(port: int, target: str = "/big.bin") -> socket.socket:
    """A client that asks for ``target`` and never reads: its worker stays busy sending."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(f"GET {target} HTTP/1.1\r\nHost: localhost\r\n\r\n".encode())
    return s


def big_file(bundle: Path) -> None:
    with open(bundle / "big.bin", "wb") as f:
        f.truncate(64 * 1024 * 1024)  # sparse: more than any socket buffers hold, no disk used


def test_beyond_max_connections_gets_503(bundle):
    big_file(bundle)
    with BundleServer(bundle, port=0, max_connections=1) as srv:
        busy = hog(srv.port)
        try:
            assert status_of(busy.recv(4096)) == 200  # it holds the only worker while the server sends
            assert status_of(get(srv.port, "/")) == 503
        finally:
            busy.close()
        time.sleep(0.2)
        assert fetch(srv.url)[2] == INDEX


def wait_until_served(port: int, within: float) -> float:
    """Seconds until a plain GET / gets 200 (a freed slot), failing after ``within``."""
    start = time.monotonic()
    while True:
        if status_of(get(port, "/")) == 200:
            return time.monotonic() - start
        assert time.monotonic() - start < within, "no slot came free"
        time.sleep(0.05)


def test_request_flood_starts_no_thread_beyond_the_limit(bundle):
    big_file(bundle)
    limit, extra = 4, 40
    with BundleServer(bundle, port=0, max_connections=limit) as srv:
        time.sleep(0.1)
        before = peak = threading.active_count()
        start = time.monotonic()
        socks = []
        try:
            for _ in range(limit + extra):  # every one asks for big.bin and reads only its first reply bytes
                socks.append(hog(srv.port))
                peak = max(peak, threading.active_count())
            replies = {s: b"" for s in socks}
            while sum(r.endswith(b"\n503 Service Unavailable\n") for r in replies.values()) < extra:
                assert time.monotonic() - start < 3, "the requests beyond the limit got no 503"
                unread = [s for s, r in replies.items() if not r.endswith(b"\n503 Service Unavailable\n")]
                for s in select.select(unread, [], [], 0.1)[0]:
                    if not replies[s].startswith(b"HTTP/1.1 200"):
                        replies[s] += s.recv(4096)
                peak = max(peak, threading.active_count())
            assert sum(status_of(r) == 503 for r in replies.values() if r) == extra
            assert sum(r.startswith(b"HTTP/1.1 200") for r in replies.values()) <= limit  # served, still sending
            assert peak <= before + limit  # one thread per worker, none for the refused
        finally:
            for s in socks:
                s.close()
        assert wait_until_served(srv.port, 3) < 3


def test_silent_connections_hold_no_worker(bundle):
    """200 connections that open and send nothing (a slow-loris crowd) take no worker and start no thread:
    a normal request still gets 200 within a few seconds, and the silent ones are cut at the head deadline."""
    with BundleServer(bundle, port=0, max_connections=4, client_timeout=3) as srv:
        time.sleep(0.1)
        before = threading.active_count()
        silent = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(200)]
        try:
            start = time.monotonic()
            for _ in range(8):  # more than the workers: none of them is held by the silent crowd
                response = get(srv.port, "/")
                assert status_of(response) == 200 and body_of(response) == INDEX
            assert time.monotonic() - start < 3
            assert threading.active_count() <= before + 4
            assert all(s.recv(1) == b"" for s in silent[:5])  # cut at the deadline, with no reply
            assert time.monotonic() - start < 6
        finally:
            for s in silent:
                s.close()


def test_slow_reader_is_cut_and_its_slot_freed(bundle):
    big_file(bundle)
    with BundleServer(bundle, port=0, max_connections=1, client_timeout=30, connection_timeout=30,
                      min_send_rate=64 * 1024, rate_window=0.75) as srv:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", srv.port))
        try:
            s.sendall(b"GET /big.bin HTTP/1.1\r\nHost: localhost\r\n\r\n")
            start = time.monotonic()
            assert status_of(s.recv(4096)) == 200  # and never read again
            assert status_of(get(srv.port, "/")) == 503  # it holds the only slot while the server sends
            wait_until_served(srv.port, 5)
            assert time.monotonic() - start < 4  # cut within two windows (1.5 s), its slot free again
        finally:
            s.close()


def test_connection_deadline(bundle):
    with open(bundle / "big.bin", "wb") as f:
        f.truncate(64 * 1024 * 1024)
    with BundleServer(bundle, port=0, client_timeout=1, connection_timeout=1.5, min_send_rate=0) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
            # Keep-alive while an idle wait (1 s) fits before the deadline, then "Connection: close".
            request = b"GET /app.js HTTP/1.1\r\nHost: localhost\r\n\r\n"
            s.sendall(request)
            assert header(one_response(s), "Connection") is None
            time.sleep(0.6)
            s.sendall(request)
            assert header(one_response(s), "Connection") == "close"
        # A download that keeps a (low) rate is still cut at the connection's deadline.
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
            s.sendall(b"GET /big.bin HTTP/1.1\r\nHost: localhost\r\n\r\n")
            start, received = time.monotonic(), 0
            with pytest.raises(ConnectionResetError):  # cut, not ended: the kernel's buffer is dropped too
                while chunk := s.recv(4096):
                    received += len(chunk)
                    time.sleep(0.01)
                    assert time.monotonic() - start < 4
            assert received < 16 * 1024 * 1024 and 1.2 < time.monotonic() - start < 3


def test_client_disconnect_mid_download(server, capfd):
    for _ in range(3):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # so the server is still writing
        s.connect(("127.0.0.1", server.port))
        s.sendall(b"GET /weights.bin HTTP/1.1\r\nHost: localhost\r\n\r\n")
        assert status_of(s.recv(4096)) == 200
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # reset, not FIN
        s.close()
    time.sleep(0.3)
    assert fetch(server.url + "weights.bin")[2] == WEIGHTS
    assert "Traceback" not in capfd.readouterr().err


def test_quiet_and_access_log(bundle, capfd):
    with BundleServer(bundle, port=0) as srv:
        fetch(srv.url)
    assert capfd.readouterr().err == ""
    with BundleServer(bundle, port=0, quiet=False) as srv:
        fetch(srv.url)
        assert status_of(get(srv.port, "/nope.js")) == 404
    lines = capfd.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert "GET / " in lines[0] and "200" in lines[0]
    assert "404" in lines[1]


# --- lifecycle and errors --------------------------------------------------------------------


def test_stop_is_idempotent_and_releases_port(bundle):
    srv = BundleServer(bundle, port=0).start()
    port = srv.port
    srv.stop()
    srv.stop()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
    BundleServer(bundle, port=port).stop()  # the port is free again


def test_serve_forever_in_own_thread(bundle):
    srv = BundleServer(bundle, port=0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    try:
        assert fetch(srv.url)[2] == INDEX
    finally:
        srv.stop()
    thread.join(timeout=2)
    assert not thread.is_alive()


def test_stop_without_start(bundle):
    BundleServer(bundle, port=0).stop()


def test_missing_root(tmp_path):
    with pytest.raises(PPONeRFError, match="nope"):
        BundleServer(tmp_path / "nope", port=0)


def test_root_without_index(tmp_path):
    (tmp_path / "app.js").write_text("x")
    with pytest.raises(PPONeRFError, match="index.html") as info:
        BundleServer(tmp_path, port=0)
    assert str(tmp_path) in str(info.value) and "\n" not in str(info.value)


def test_port_in_use(server, bundle):
    with pytest.raises(PPONeRFError, match=rf"cannot listen on 127\.0\.0\.1:{server.port}: .*pick another --port"):
        BundleServer(bundle, port=server.port)
    assert fetch(server.url)[2] == INDEX  # the first server is unaffected
