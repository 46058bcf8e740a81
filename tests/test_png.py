"""utils.png: grey PNG decoding equal to OpenCV's, and every file it declines left to OpenCV.

The PNGs are built here, row by row with a chosen filter type (numpy filters from the original
values, as an encoder does), so that each of the five filters is decoded; OpenCV's decode of
the same bytes is the reference.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from ogul_hloc.utils.io import read_image
from ogul_hloc.utils.png import png_gray, unfilter_gray


def _filtered(rgb: np.ndarray, types: np.ndarray) -> bytes:
    """The scanlines of rgb (h, w, 3) uint8, row y filtered with types[y] (0-4; above 4: a
    type byte no decoder knows, before the unfiltered row)."""
    h, w, _ = rgb.shape
    x = rgb.reshape(h, 3 * w).astype(np.int32)
    up = np.vstack([np.zeros((1, 3 * w), np.int32), x[:-1]])
    left = np.hstack([np.zeros((h, 3), np.int32), x[:, :-3]])
    ul = np.hstack([np.zeros((h, 3), np.int32), up[:, :-3]])
    p = left + up - ul
    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
    pred = [np.zeros_like(x), left, up, (left + up) // 2, paeth]
    rows = [
        np.concatenate([[t], (x[y] - pred[0 if t > 4 else t][y]) % 256]).astype(np.uint8)
        for y, t in enumerate(types)
    ]
    return b"".join(r.tobytes() for r in rows)


def _chunk(kind: bytes, body: bytes) -> bytes:
    """One PNG chunk with its CRC."""
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(rgb: np.ndarray, types, extra: tuple[bytes, ...] = (), split: int = 1) -> bytes:
    """An 8-bit RGB PNG of rgb with the given row filters, extra chunks before the image data
    and its zlib stream in ``split`` IDAT chunks."""
    h, w, _ = rgb.shape
    z = zlib.compress(_filtered(rgb, np.asarray(types)), 6)
    cut = np.linspace(0, len(z), split + 1).astype(int)
    idat = b"".join(_chunk(b"IDAT", z[a:b]) for a, b in zip(cut[:-1], cut[1:]))
    ihdr = _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    return b"\x89PNG\r\n\x1a\n" + ihdr + b"".join(extra) + idat + _chunk(b"IEND", b"")


def _image(seed: int, h: int = 37, w: int = 53) -> np.ndarray:
    """Random colours, smooth ramps, grey pixels (R = G = B) and saturated ones."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    rgb[: h // 3] = np.linspace(0, 255, w, dtype=np.uint8)[None, :, None]  # grey ramp
    rgb[h // 3 : h // 2, :, 1] = rgb[h // 3 : h // 2, :, 0]  # two channels equal
    rgb[-3:] = rng.choice([0, 255], (3, w, 3)).astype(np.uint8)
    return rgb


def _cv2_gray(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_png_gray_equals_opencv_for_every_filter(seed):
    rgb = _image(seed)
    rng = np.random.default_rng(10 + seed)
    for types in ([0] * 37, [1] * 37, [2] * 37, [3] * 37, [4] * 37, rng.integers(0, 5, 37)):
        data = _png(rgb, types, split=1 + seed)
        # the encoder is right: OpenCV's colour decode gives the image back
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), 1)[..., ::-1], rgb)
        out = png_gray(data, zlib.decompress)
        assert out is not None and out.dtype == np.uint8
        assert np.array_equal(out, _cv2_gray(data))


def test_png_gray_is_the_weighted_sum_where_channels_differ():
    rgb = _image(3)
    out = png_gray(_png(rgb, [4] * 37), zlib.decompress)
    r, g, b = (rgb[..., k].astype(np.int64) for k in range(3))
    want = np.where((r == g) & (r == b), r, (9797 * r + 19234 * g + 3737 * b) >> 15)
    assert np.array_equal(out, want)


def test_png_gray_declines_what_it_does_not_handle():
    rgb = _image(4)
    good = _png(rgb, [4] * 37)
    assert png_gray(good, None) is None  # no inflate: OpenCV decodes
    gamma = _chunk(b"gAMA", struct.pack(">I", 45455))
    with_gamma = _png(rgb, [4] * 37, (gamma,))
    assert png_gray(with_gamma, zlib.decompress) is None
    # libpng's gamma path gives other values there, so declining it is needed
    assert not np.array_equal(_cv2_gray(with_gamma), _cv2_gray(good))
    bad_crc = bytearray(good)
    bad_crc[8 + 25 + 10] ^= 1  # a byte of the IDAT data
    assert png_gray(bytes(bad_crc), zlib.decompress) is None
    grey = cv2.imencode(".png", rgb[..., 0])[1].tobytes()  # colour type 0
    assert png_gray(grey, zlib.decompress) is None
    deep = cv2.imencode(".png", rgb.astype(np.uint16) * 257)[1].tobytes()  # 16 bits
    assert png_gray(deep, zlib.decompress) is None
    bad_filter = _png(rgb, [4] * 36 + [5])
    assert png_gray(bad_filter, zlib.decompress) is None
    short = _png(rgb[:-1], [4] * 36).replace(
        struct.pack(">II", 53, 36), struct.pack(">II", 53, 37)
    )  # IHDR says one row more than the stream holds (its CRC made to fit)
    i = short.index(b"IHDR")
    short = short[: i + 17] + struct.pack(">I", zlib.crc32(short[i : i + 17])) + short[i + 21 :]
    assert png_gray(short, zlib.decompress) is None
    assert png_gray(b"not a png", zlib.decompress) is None


def test_unfilter_gray_rejects_unknown_filter_types():
    raw = np.zeros(2 * (3 * 4 + 1), np.uint8)
    assert unfilter_gray(raw, 2, 4)[1]
    raw[13] = 7
    assert not unfilter_gray(raw, 2, 4)[1]


def test_read_image_grey_png_equals_opencv(tmp_path):
    rgb = _image(5, 64, 80)
    rng = np.random.default_rng(5)
    path = tmp_path / "a.png"
    path.write_bytes(_png(rgb, rng.integers(0, 5, 64)))
    assert np.array_equal(read_image(path, grayscale=True), cv2.imread(str(path), 0))
    assert np.array_equal(read_image(path), rgb)
