"""Image reading, conversion to float RGBA and back to 8 bits, compositing, area downscaling.

Every image becomes a float32 ``(H, W, 4)`` RGBA array in [0, 1] with *straight*
(not premultiplied) alpha; images without alpha get alpha = 1.

Readers: 8-bit PNG / JPEG go through imageio (Pillow). 16-bit PNGs (grey, grey+alpha,
RGB, RGBA) are decoded here with zlib, since Pillow drops 16-bit colour PNGs to 8 bits;
``write_png`` is the matching minimal encoder (8- or 16-bit, 1 to 4 channels), used for
depth maps and tests.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from ppo_nerf.errors import DatasetError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # PNG colour type -> channels (no palette)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Reads an image file as float32 RGBA ``(H, W, 4)`` in [0, 1].

    Raises DatasetError naming the file where it is missing, truncated or undecodable.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(33)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read image ({e.strerror or e})") from None
    try:
        if head[:8] == _PNG_SIGNATURE and len(head) >= 29 and head[24] == 16 and head[28] == 0:
            raw = _read_png16(path)
        else:
            import imageio.v3 as iio

            raw = np.asarray(iio.imread(path, plugin="pillow"))
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 - any decoder failure is a bad input file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DatasetError(f"{path}: truncated or undecodable image ({msg})") from None
    try:
        return to_rgba_float(raw)
    except ValueError as e:
        raise DatasetError(f"{path}: {e}") from None


def to_rgba_float(raw: np.ndarray) -> np.ndarray:
    """Converts grey / grey+alpha / RGB / RGBA of any integer or float dtype to float32 RGBA."""
    a = np.asarray(raw)
    if a.dtype == np.bool_:
        a = a.astype(np.float32)
    elif np.issubdtype(a.dtype, np.integer):
        if a.dtype == np.uint8:
            scale = 255.0
        elif a.dtype == np.uint16:
            scale = 65535.0
        else:  # e.g. int32 from Pillow's "I" mode: 16-bit data
            scale = 65535.0 if a.max(initial=0) > 255 else 255.0
        a = a.astype(np.float32) / scale
    else:
        a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"unsupported image shape {tuple(np.asarray(raw).shape)}")
    h, w, c = a.shape
    out = np.ones((h, w, 4), dtype=np.float32)
    if c in (1, 2):
        out[..., :3] = a[..., :1]
        if c == 2:
            out[..., 3] = a[..., 1]
    else:
        out[..., :c] = a
    return np.clip(out, 0.0, 1.0)


def downscale_area(rgba: np.ndarray, factor: int) -> np.ndarray:
    """Area (box) filter downscale of straight-alpha RGBA ``(..., H, W, 4)`` by ``factor``.

    Averages premultiplied colour over ``factor x factor`` blocks and un-premultiplies where
    alpha > 0, so compositing on any background commutes with downscaling. Sizes not
    divisible by ``factor`` are floored: the trailing rows/columns (bottom/right) are
    cropped, which keeps pixel coordinates mapping exactly (u_new = u_old / factor).
    """
    if factor == 1:
        return rgba
    if factor < 1:
        raise ValueError(f"downscale factor must be >= 1, got {factor}")
    h, w = rgba.shape[-3], rgba.shape[-2]
    nh, nw = h // factor, w // factor
    if nh == 0 or nw == 0:
        raise ValueError(f"image of {w}x{h} is smaller than the downscale factor {factor}")
    x = rgba[..., : nh * factor, : nw * factor, :].astype(np.float32)
    alpha = x[..., 3:4]
    pm = np.concatenate([x[..., :3] * alpha, alpha], axis=-1)
    pm = pm.reshape(*x.shape[:-3], nh, factor, nw, factor, 4).mean(axis=(-4, -2))
    a = pm[..., 3:4]
    rgb = np.where(a > 0, pm[..., :3] / np.maximum(a, 1e-12), 0.0)
    return np.concatenate([np.clip(rgb, 0.0, 1.0), a], axis=-1).astype(np.float32)


# ----------------------------------------------------------------------------- PNG codec


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    p = a.astype(np.int16) + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


def _read_png16(path: Path) -> np.ndarray:
    """Decodes a non-interlaced 16-bit PNG (grey, grey+alpha, RGB, RGBA) to uint16."""
    data = path.read_bytes()
    pos, idat, ihdr = 8, [], None
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        ctype = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if len(body) < length:
            raise ValueError("file ends inside a chunk")
        if ctype == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif ctype == b"IDAT":
            idat.append(body)
        elif ctype == b"IEND":
            break
        pos += 12 + length
    else:
        raise ValueError("no IEND chunk")
    if ihdr is None:
        raise ValueError("no IHDR chunk")
    w, h, depth, color, _, _, interlace = ihdr
    if depth != 16 or color not in _PNG_CHANNELS or interlace != 0:
        raise ValueError(f"unsupported PNG (depth {depth}, colour type {color}, interlace {interlace})")
    ch = _PNG_CHANNELS[color]
    bpp = 2 * ch
    stride = w * bpp
    raw = zlib.decompress(b"".join(idat))
    if len(raw) != h * (stride + 1):
        raise ValueError("pixel data has the wrong length")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, stride + 1)
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.uint8)
    for y in range(h):
        ftype, line = rows[y, 0], rows[y, 1:].copy()
        if ftype == 1:  # Sub: running sum over pixels, per byte, modulo 256
            line = (line.reshape(w, bpp).astype(np.uint64).cumsum(axis=0) % 256).astype(np.uint8).ravel()
        elif ftype == 3 or ftype == 4:
            # Average / Paeth depend on the reconstructed left neighbour: per pixel.
            for x in range(0, stride, bpp):
                left = line[x - bpp : x] if x >= bpp else np.zeros(bpp, np.uint8)
                up = prev[x : x + bpp]
                if ftype == 3:
                    pred = ((left.astype(np.uint16) + up) // 2).astype(np.uint8)
                else:
                    ul = prev[x - bpp : x] if x >= bpp else np.zeros(bpp, np.uint8)
                    pred = _paeth(left, up, ul)
                line[x : x + bpp] = line[x : x + bpp] + pred
        elif ftype == 2:
            line = line + prev
        elif ftype != 0:
            raise ValueError(f"bad PNG filter type {ftype}")
        out[y] = line
        prev = line
    img = out.view(">u2").reshape(h, w, ch).astype(np.uint16)
    return img[..., 0] if ch == 1 else img


def composite(rgba, background):
    """Straight-alpha RGBA (..., 4) over a background (3,) or (..., 3): rgb * a + bg * (1 - a) -> (..., 3).

    Works on torch tensors and numpy arrays alike; the one place the project composites."""
    alpha = rgba[..., 3:4]
    return rgba[..., :3] * alpha + background * (1.0 - alpha)


def to_uint8(image) -> np.ndarray:
    """Floats in [0, 1] (a torch tensor or a numpy array, any shape) -> uint8, clamped and rounded."""
    a = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    return (np.clip(a, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Writes a uint8 or uint16 ``(H, W)`` or ``(H, W, C)`` (C = 1..4) array as PNG."""
    a = np.asarray(image)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_png needs uint8 or uint16, got {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    h, w, ch = a.shape
    color = {1: 0, 2: 4, 3: 2, 4: 6}[ch]
    depth = 8 if a.dtype == np.uint8 else 16
    be = a.astype(">u2") if depth == 16 else a
    rows = np.ascontiguousarray(be).view(np.uint8).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(t: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + t + body + struct.pack(">I", zlib.crc32(t + body) & 0xFFFFFFFF)

    png = (
        _PNG_SIGNATURE
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
    Path(path).write_bytes(png)
