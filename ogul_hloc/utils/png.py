"""Grey images from 8-bit RGB PNG files, equal bit for bit to ``cv2.imdecode(...,
IMREAD_GRAYSCALE)``, in about half its time.

OpenCV decodes a PNG with libpng and makes it grey with ``png_set_rgb_to_gray`` (0.299, 0.587):
a pixel whose three values differ becomes (9797·R + 19234·G + 13737·B) >> 15, one whose
values are equal keeps them. Without a gAMA or sRGB chunk libpng applies no gamma there, so the
sum is all. Here the IDAT stream is inflated by ISA-L (package ``isal``, the extra ``fast``:
zlib's bytes in half zlib's time), and one compiled pass undoes the scanline filters and makes
the grey values (libpng's unfiltering was half of OpenCV's time). Without isal nothing is
gained (Python's zlib inflates slower than OpenCV's libpng), so ``png_gray`` then declines.
It returns None for whatever it does not handle (other bit depths and colour types,
interlacing, gamma, chromaticities, transparency, an EXIF orientation, a bad CRC, a short or
long stream): the caller decodes those with OpenCV, so that every file gives OpenCV's array or
OpenCV's error.
"""

from __future__ import annotations

import struct
import time
import zlib
from collections.abc import Callable

import numba
import numpy as np

try:  # ISA-L's inflate: the same output as zlib's, about twice as fast
    from isal.isal_zlib import decompress as INFLATE
except ImportError:  # pragma: no cover - depends on the environment
    INFLATE = None

SIGNATURE = b"\x89PNG\r\n\x1a\n"
# chunks after which libpng (as OpenCV sets it up) may not give the plain weighted sum
_DECLINED = {
    b"gAMA",
    b"sRGB",
    b"cHRM",
    b"cICP",
    b"mDCV",
    b"cLLI",
    b"tRNS",
    b"PLTE",
    b"eXIf",
    b"sBIT",
}
# libpng's fixed-point coefficients of png_set_rgb_to_gray(png, 1, 0.299, 0.587): /32768
RED, GREEN = 9797, 19234
BLUE = 32768 - RED - GREEN
_FIRST_CALL_S: list[float] = []  # seconds of this process's first call (compile or load)


@numba.njit(inline="always")
def _paeth(a: int, b: int, c: int) -> int:
    """The PNG Paeth predictor of left a, up b, upper-left c, without branches."""
    p, q = b - c, a - c
    pa, pb, pc = np.abs(p), np.abs(q), np.abs(p + q)
    r = b + (c - b) * np.int32(pb > pc)
    return r + (a - r) * (np.int32(pa <= pb) & np.int32(pa <= pc))


@numba.njit(cache=True)
def unfilter_gray(raw: np.ndarray, h: int, w: int) -> tuple[np.ndarray, bool]:
    """(grey (h, w) uint8, ok) of the inflated scanlines ``raw`` of an 8-bit RGB PNG: each
    row's filter undone (0 none, 1 sub, 2 up, 3 average, 4 Paeth) and its pixels made grey as
    libpng's rgb_to_gray makes them; ok is False on a filter type above 4."""
    stride = 3 * w
    rows = np.zeros((2, stride), np.int32)  # the previous row (zeros above the first) and this
    out = np.empty((h, w), np.uint8)
    for y in range(h):
        pos = y * (stride + 1)
        ft = raw[pos]
        if ft > 4:
            return out, False
        s = raw[pos + 1 : pos + 1 + stride]
        prev, cur = rows[y % 2 ^ 1], rows[y % 2]
        a0 = a1 = a2 = c0 = c1 = c2 = np.int32(0)  # left and upper-left pixel, per channel
        for x in range(w):
            i = 3 * x
            b0, b1, b2 = prev[i], prev[i + 1], prev[i + 2]
            if ft == 0:
                p0 = p1 = p2 = np.int32(0)
            elif ft == 1:
                p0, p1, p2 = a0, a1, a2
            elif ft == 2:
                p0, p1, p2 = b0, b1, b2
            elif ft == 3:
                p0, p1, p2 = (a0 + b0) >> 1, (a1 + b1) >> 1, (a2 + b2) >> 1
            else:
                p0, p1, p2 = _paeth(a0, b0, c0), _paeth(a1, b1, c1), _paeth(a2, b2, c2)
            a0 = (np.int32(s[i]) + p0) & 255
            a1 = (np.int32(s[i + 1]) + p1) & 255
            a2 = (np.int32(s[i + 2]) + p2) & 255
            cur[i], cur[i + 1], cur[i + 2] = a0, a1, a2
            c0, c1, c2 = b0, b1, b2
            if a0 != a1 or a0 != a2:
                out[y, x] = (RED * a0 + GREEN * a1 + BLUE * a2) >> 15
            else:
                out[y, x] = a0
    return out, True


def _chunks(data: bytes) -> tuple[tuple, list[memoryview]] | None:
    """(IHDR fields, IDAT payloads) of a PNG whose chunks are sound and none declined."""
    if data[:8] != SIGNATURE:
        return None
    data = memoryview(data)  # slices without copies
    pos, ihdr, idat, last = 8, None, [], b""
    while pos + 12 <= len(data):
        (n,) = struct.unpack_from(">I", data, pos)
        kind, end = bytes(data[pos + 4 : pos + 8]), pos + 12 + n
        if end > len(data) or kind in _DECLINED:
            return None
        if kind in (b"IHDR", b"IDAT"):
            body = data[pos + 8 : end - 4]
            if zlib.crc32(data[pos + 4 : end - 4]) != struct.unpack_from(">I", data, end - 4)[0]:
                return None
            if kind == b"IHDR":
                if ihdr is not None or n != 13:
                    return None
                ihdr = struct.unpack(">IIBBBBB", body)
            elif ihdr is None or (idat and last != b"IDAT"):  # libpng refuses split IDATs
                return None
            else:
                idat.append(body)
        elif kind == b"IEND":
            break
        pos, last = end, kind
    return (ihdr, idat) if ihdr is not None and idat else None


def png_gray(data: bytes, inflate: Callable[[bytes], bytes] | None = INFLATE) -> np.ndarray | None:
    """``cv2.imdecode(data, IMREAD_GRAYSCALE)`` of an 8-bit RGB PNG, or None when ``data`` is
    anything else or there is no ``inflate`` (the caller then decodes it with OpenCV)."""
    if inflate is None:
        return None
    parsed = _chunks(data)
    if parsed is None:
        return None
    (w, h, depth, colour, method, filtering, interlace), idat = parsed
    if (depth, colour, method, filtering, interlace) != (8, 2, 0, 0, 0) or not w or not h:
        return None
    try:
        raw = inflate(b"".join(idat))
    except Exception:  # zlib's or isal's error: OpenCV then reports the file
        return None
    if len(raw) != h * (3 * w + 1):
        return None
    out, ok = unfilter_gray(np.frombuffer(raw, np.uint8), h, w)
    return out if ok else None


def warm_up() -> float:
    """Run the kernel once on a tiny input (compiles it or loads it from the cache); the
    seconds this process's first call took (later calls run nothing)."""
    if not _FIRST_CALL_S:
        t = time.perf_counter()
        unfilter_gray(np.zeros(7, np.uint8), 1, 2)
        _FIRST_CALL_S.append(time.perf_counter() - t)
    return _FIRST_CALL_S[0]
