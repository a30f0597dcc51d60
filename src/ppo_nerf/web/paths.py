"""Which file a request target names, and with which Content-Type: the part of the bundle server
that decides what may be read, kept apart from the HTTP handling so it can be read (and tested)
on its own."""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import quote, unquote_to_bytes, urlsplit

# Explicit table rather than `mimetypes`: the system tables differ between machines, and a browser
# refuses an ES module unless it is served with a JavaScript MIME type.
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".map": "application/json",
    ".bin": "application/octet-stream",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".webp": "image/webp",
    ".ico": "image/x-icon",
    ".svg": "image/svg+xml",
    ".wasm": "application/wasm",
    ".glsl": "text/plain; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
}
DEFAULT_CONTENT_TYPE = "application/octet-stream"

_BAD_PERCENT = re.compile(r"%(?![0-9A-Fa-f]{2})")

def content_type(path: str) -> str:
    """The Content-Type for a file name, by its extension."""
    return CONTENT_TYPES.get(os.path.splitext(path)[1].lower(), DEFAULT_CONTENT_TYPE)


def _inside(root: str, real: str) -> bool:
    """Whether a fully resolved path lies under root and is not hidden (say via a symlink to .git)."""
    try:
        if os.path.commonpath([root, real]) != root:
            return False
    except ValueError:  # different drives on Windows
        return False
    rel = os.path.relpath(real, root)
    return rel == "." or not any(part.startswith(".") for part in Path(rel).parts)


def split_target(target: str) -> tuple[str | None, str] | None:
    """``(authority, path)`` of an absolute-form target (RFC 9112 3.2.2), ``(None, target)`` of any
    other; None where the URL does not parse. The authority is the request's Host (hosts.py)."""
    if target[:7].lower() == "http://" or target[:8].lower() == "https://":
        try:
            parts = urlsplit(target)
        except ValueError:
            return None
        return parts.netloc, parts.path or "/"
    return None, target


def resolve_target(root: str, target: str) -> tuple[int, str]:
    """Map a request target to ``(200, file path)``, ``(301, redirect location)``, ``(400, "")`` or ``(404, "")``.

    ``root`` must already be a realpath. Nothing outside it is ever returned, whatever the encoding.
    """
    split = split_target(target)
    if split is None:
        return 400, ""
    path = split[1].split("#", 1)[0].split("?", 1)[0]
    if not path.startswith("/") or not path.isascii() or _BAD_PERCENT.search(path):
        return 400, ""
    try:
        # Exactly once: "%252e" becomes the literal name "%2e", never a second-round "."
        path = unquote_to_bytes(path).decode("utf-8")
    except UnicodeDecodeError:
        return 400, ""
    if "\\" in path or any(ord(c) < 32 or ord(c) == 127 for c in path):
        return 400, ""
    parts = [p for p in path.split("/") if p]
    if any(p.startswith(".") for p in parts):  # "..", "." and hidden files alike
        return 404, ""
    # Defence in depth: even with ".." gone, a symlink may lead out, so compare real paths.
    real = os.path.realpath(os.path.join(root, *parts))
    if not _inside(root, real):
        return 404, ""
    if os.path.isdir(real):
        if parts and not path.endswith("/"):
            # Redirect so that relative URLs inside that index.html resolve against the folder.
            # Built from the checked segments, so it cannot become "//evil.example/".
            return 301, quote("/" + "/".join(parts) + "/")
        real = os.path.realpath(os.path.join(real, "index.html"))
        if not _inside(root, real):
            return 404, ""
    if not os.path.isfile(real):
        return 404, ""
    return 200, real
