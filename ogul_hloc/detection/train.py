"""Train WindowNet on LabelMeFacade and SPB facades (time-budgeted, checkpointing, resumable).

python -m ogul_hloc.detection.train --data ../shared/data/labelmefacade \
    --spb ../shared/data/spb-facades --classes window,door,sign,arch \
    --init ogul_hloc/weights/windownet.pt --out /work/train-ckpt/multi.pt --minutes 60 \
    --until 17:00 --threads 1
python -m ogul_hloc.detection.train ... --resume /work/train-ckpt/multi.pt.resume.pt

Without ``--spb``, ``--classes`` and ``--resume`` it trains the single-class window detector
on LabelMeFacade as before (``labelmefacade_split.json`` or ``--split``); otherwise the splits
come from ``splits/scene_split.json``. Validation (the operating threshold) uses val only.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .. import logger
from ..geometry.quads import boxes_to_quads
from ..utils.classes import BOX_CLASSES
from ..utils.device import resolve_device
from ..utils.errors import USER_ERROR_STATUS, USER_ERRORS, error_line
from ..utils.io import InputError
from .labelme import Sample, load_samples, load_split
from .model import STRIDE, build_model

DEFAULT_CONFIG = {"widths": [16, 32, 80, 160, 224], "blocks": [0, 1, 2, 3, 2], "neck": 48}
# a class other than windows gets its own operating threshold with at least this many val boxes
MIN_CLASS_GT = 30


# ----------------------------------------------------------------------------- night options
# the command-line flag of each NightRendering field
NIGHT_FLAGS = {"p_night": "--p-night", "extended": "--extended-night",
               "shop_fronts": "--shop-fronts", "low_light": "--low-light",
               "floodlit": "--floodlit", "projection": "--projection"}  # fmt: skip


# the extended rendering's own options (each needs ``extended``)
NIGHT_SUBOPTIONS = ("shop_fronts", "low_light", "floodlit", "projection")


@dataclasses.dataclass(frozen=True)
class NightRendering:
    """How training renders night crops: their share and which extended renderings are on."""

    p_night: float = 0.5  # share of the crops rendered at night (the rest: day jitter)
    extended: bool = False  # night_augment_extended instead of night_augment
    shop_fronts: bool = False  # with extended: lit ground-floor shop windows
    low_light: bool = False  # with extended: half the renderings as noisy auto-exposed captures
    floodlit: bool = False  # with extended: a third of them floodlit from below
    projection: bool = False  # with extended: a quarter of them under a festival projection

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_night <= 1.0:  # NaN fails too
            raise ValueError(f"night rendering: p_night must lie in [0, 1], got {self.p_night}")
        subs = [f for f in NIGHT_SUBOPTIONS if getattr(self, f)]
        if subs and not self.extended:
            flags = ", ".join(f"{f} ({NIGHT_FLAGS[f]})" for f in subs)
            raise ValueError(
                f"night rendering: {flags} need(s) extended ({NIGHT_FLAGS['extended']})"
            )


def stored_night(state: dict) -> NightRendering | None:
    """The night rendering a resume state stores (None: written before it was stored)."""
    stored = state.get("night")
    return None if stored is None else NightRendering(**stored)


def resumed_night(
    resume: Path, stored: NightRendering | None, given: NightRendering | None
) -> NightRendering:
    """The night options of a run resumed from ``resume``: the stored ones (others refused)."""
    if stored is None:  # a state written before they were stored: the given ones, unchecked
        night = given or NightRendering()
        logger.warning("%s stores no night rendering options (written before they were stored): "
                       "resuming with %s, unchecked", resume, night)  # fmt: skip
        return night
    if given is not None:
        refuse_other_night(resume, dataclasses.asdict(given), stored)
    return stored


def refuse_other_night(resume: Path, given: dict, stored: NightRendering) -> None:
    """InputError naming ``resume`` and the ``given`` fields that differ from ``stored``, if any."""
    diff = [f"{k} ({NIGHT_FLAGS[k]}): given {v}, stored {getattr(stored, k)}"
            for k, v in given.items() if v != getattr(stored, k)]  # fmt: skip
    if diff:
        raise InputError(
            f"{resume}: the night rendering differs from the one the run was trained with: "
            f"{'; '.join(diff)} (leave the night options out to resume with the stored ones)"
        )


# ----------------------------------------------------------------------------- augmentation
def night_augment(
    img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, lit_mask: np.ndarray | None = None
) -> np.ndarray:
    """Imitate night on a float RGB image in [0,1]: lit windows, exposure/gamma drop, tint,
    street-lamp glow and sensor noise. Returns a new float32 image.

    ``lit_mask`` (M,) bool, when given, is filled with which boxes were lit."""
    h, w = img.shape[:2]
    luma = img.mean(axis=2, keepdims=True)
    # exposure and gamma drop
    gamma = rng.uniform(1.2, 2.4)
    expo = math.exp(rng.uniform(math.log(0.06), math.log(0.5)))
    out = np.power(np.clip(img, 0, 1), gamma) * expo
    # colour temperature of the ambient light (sodium orange .. cold blue)
    t = rng.uniform(-1.0, 1.0)
    tint = (
        np.array([1.0 + 0.25 * t, 1.0, 1.0 - 0.35 * t], np.float32)
        if t > 0
        else np.array([1.0 + 0.25 * t, 1.0 + 0.05 * t, 1.0 - 0.2 * t], np.float32)
    )
    out = out * tint
    # randomly lit windows: warm light inside a random subset of the GT boxes
    if len(boxes):
        lit = rng.random(len(boxes)) < rng.uniform(0.1, 0.7)
        if lit_mask is not None:
            lit_mask[:] = lit
        for b in boxes[lit]:
            x0, y0 = max(int(b[0] + 0.5), 0), max(int(b[1] + 0.5), 0)
            x1, y1 = min(int(b[2] + 0.5) + 1, w), min(int(b[3] + 0.5) + 1, h)
            if x1 <= x0 or y1 <= y0:
                continue
            warm = np.array([1.0, rng.uniform(0.65, 0.9), rng.uniform(0.3, 0.6)], np.float32)
            inten = rng.uniform(0.4, 1.0)
            patch = luma[y0:y1, x0:x1]
            out[y0:y1, x0:x1] = np.maximum(out[y0:y1, x0:x1], inten * warm * (0.6 + 0.4 * patch))
    # street-lamp glow
    if rng.random() < 0.5:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        r = rng.uniform(0.2, 0.8) * max(h, w)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        glow = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None]
        out = out + glow * rng.uniform(0.05, 0.3) * np.array([1.0, 0.75, 0.4], np.float32)
    # sensor noise (read + shot noise) and mild blur
    sigma = rng.uniform(0.003, 0.04)
    out = out + rng.normal(0, 1, out.shape).astype(np.float32) * (
        sigma + 0.05 * np.sqrt(np.clip(out, 0, 1))
    ) * rng.uniform(0.2, 1.0)
    if rng.random() < 0.3:
        out = cv2.GaussianBlur(out, (3, 3), 0)
    return np.clip(out, 0, 1).astype(np.float32)


def _box_slices(b: np.ndarray, h: int, w: int) -> tuple[slice, slice] | None:
    """Integer row/column slices of a pixel box clipped to the image (None if empty)."""
    x0, y0 = max(int(b[0] + 0.5), 0), max(int(b[1] + 0.5), 0)
    x1, y1 = min(int(b[2] + 0.5) + 1, w), min(int(b[3] + 0.5) + 1, h)
    return (slice(y0, y1), slice(x0, x1)) if x1 > x0 and y1 > y0 else None


def water_reflection(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Mirror the image above a horizon into rippled, darkened water below it; the horizon row."""
    h, w = img.shape[:2]
    yh = rng.uniform(0.5, 0.85) * h
    rows = np.arange(h, dtype=np.float32)
    below = rows > yh
    d = rows[below] - yh
    src_y = np.clip(yh - d, 0, h - 1)
    amp = rng.uniform(0.5, 4.0) * (1 + d / max(h - yh, 1) * 3)
    phase = rng.uniform(0, 2 * np.pi)
    freq = rng.uniform(0.15, 0.6)
    xs = np.arange(w, dtype=np.float32)[None, :] + (amp * np.sin(freq * d + phase))[:, None]
    map_x = xs.astype(np.float32)
    map_y = np.repeat(src_y[:, None], w, 1).astype(np.float32)
    refl = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    k = int(rng.integers(1, 4)) * 2 + 1
    refl = cv2.GaussianBlur(refl, (1, k), 0)
    water = np.array([0.01, 0.015, 0.02], np.float32) * rng.uniform(0.3, 1.5)
    out = img.copy()
    out[below] = water + refl * rng.uniform(0.3, 0.75)
    return out, float(yh)


def lamp_row(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A row of street lamps along a line: bright cores with glare halos; image and centres."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    n = int(rng.integers(3, 10))
    p0 = np.array([rng.uniform(-0.1, 0.5) * w, rng.uniform(0.1, 0.9) * h])
    p1 = np.array([rng.uniform(0.5, 1.1) * w, rng.uniform(0.1, 0.9) * h])
    t = np.linspace(0, 1, n)
    pts = p0[None] + t[:, None] * (p1 - p0)[None]
    core = rng.uniform(1.0, 3.0)
    halo = core * rng.uniform(4, 10)
    col = np.array([1.0, rng.uniform(0.6, 0.95), rng.uniform(0.3, 0.8)], np.float32)
    d2 = (xx[None] - pts[:, 0, None, None]) ** 2 + (yy[None] - pts[:, 1, None, None]) ** 2
    g = (np.exp(-d2 / (2 * core**2)) * 1.5 + np.exp(-d2 / (2 * halo**2)) * 0.35).sum(0)
    return img + g[..., None] * col * rng.uniform(0.5, 1.0), pts


def wall_projection(img: np.ndarray, albedo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A pool of light projected onto a wall: added in proportion to the wall's ``albedo``
    (the day image), so it lights texture and leaves black stay black."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    ax, ay = rng.uniform(0.05, 0.3) * w, rng.uniform(0.05, 0.4) * h
    r = ((xx - cx) / ax) ** 2 + ((yy - cy) / ay) ** 2
    m = np.clip((1.2 - r) / 0.4, 0, 1)[..., None]
    col = np.array([1.0, rng.uniform(0.7, 1.0), rng.uniform(0.4, 0.9)], np.float32)
    return img + m * col * rng.uniform(0.3, 1.2) * np.sqrt(np.clip(albedo, 0, 1)) * 0.6


def lamps_and_projections(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rows of street lamps with glare, and pools of light projected onto the walls."""
    out = img.copy()
    if rng.random() < 0.6:
        out, _ = lamp_row(out, rng)
    for _ in range(int(rng.integers(0, 3))):
        out = wall_projection(out, img, rng)
    return out


def ground_floor(boxes: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Windows of the lowest storey: class 0 boxes whose bottom lies within half a median
    window height of the lowest window bottom (M,) bool."""
    win = classes == 0
    if not win.any():
        return win
    hgt = np.median(boxes[win, 3] - boxes[win, 1])
    return win & (boxes[:, 3] >= boxes[win, 3].max() - 0.5 * hgt)


def lit_shop_fronts(
    out: np.ndarray, day: np.ndarray, boxes: np.ndarray, which: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Light the ``which`` boxes as shop windows: bright, near-white display light over the day
    texture, spilling onto the pavement / wall below (a glow fading over half a box height)."""
    h, w = out.shape[:2]
    out = out.copy()
    for b in boxes[which]:
        sl = _box_slices(b, h, w)
        if sl is None:
            continue
        col = np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.6, 0.95)], np.float32)
        inten = rng.uniform(0.7, 1.0)
        out[sl] = np.maximum(out[sl], inten * col * (0.55 + 0.45 * day[sl]))
        y1, n = sl[0].stop, max(int(0.5 * (sl[0].stop - sl[0].start)), 1)
        rows = np.arange(y1, min(y1 + n, h))
        if len(rows):
            fade = (1 - (rows - y1) / n)[:, None, None].astype(np.float32) * 0.5 * inten
            out[rows, sl[1]] = out[rows, sl[1]] + fade * col * (0.3 + 0.7 * day[rows, sl[1]])
    return out


def low_light_capture(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An auto-exposed night capture of a dark float RGB image: shot and read noise at the
    sensor, a digital gain that lifts the mean luma, blotchy low-resolution chroma noise, JPEG."""
    h, w = img.shape[:2]
    gain = float(np.clip(rng.uniform(0.12, 0.4) / max(float(img.mean()), 1e-3), 1.0, 12.0))
    electrons = rng.uniform(200.0, 2000.0)  # at full scale, before the gain
    var = np.clip(img, 0, None) / electrons + rng.uniform(1e-6, 2e-5)
    out = img + rng.standard_normal(img.shape).astype(np.float32) * np.sqrt(var)
    cell = int(rng.integers(2, 5))
    chroma = rng.normal(0, rng.uniform(0.002, 0.01), (h // cell + 1, w // cell + 1, 3))
    chroma = cv2.resize(chroma.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    out = out + chroma - chroma.mean(2, keepdims=True)
    out = np.clip(out * gain, 0, 1) ** rng.uniform(0.8, 1.0)
    u8 = (out * 255 + 0.5).astype(np.uint8)
    _, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 90))])
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0


def soft_hull(boxes: np.ndarray, shape: tuple[int, int], grow: float, soften: float) -> np.ndarray:
    """(h, w) float32 mask of the convex hull of the boxes, dilated by ``grow`` and blurred by
    ``soften`` times their median size (the facade they lie on)."""
    size = float(np.median(np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])))
    mask = np.zeros(shape, np.uint8)
    pts = np.round(boxes_to_quads(boxes).reshape(-1, 2)).astype(np.int32)
    cv2.fillConvexPoly(mask, cv2.convexHull(pts), 1)
    k = 2 * max(int(grow * size), 1) + 1
    mask = cv2.dilate(mask, np.ones((k, k), np.uint8)).astype(np.float32)
    return cv2.GaussianBlur(mask, (0, 0), max(soften * size, 1.0))


def floodlit_facade(
    out: np.ndarray,
    day: np.ndarray,
    boxes: np.ndarray,
    classes: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """A facade washed by floodlights from below: the day texture lit in a warm or white light
    over the hull of the labelled boxes, fading upwards, while the glass of its windows stays
    dark. Fewer than 3 boxes: unchanged."""
    h, w = out.shape[:2]
    if len(boxes) < 3:
        return out
    mask = soft_hull(boxes, (h, w), 0.4, 0.15)
    rows = np.nonzero(mask.max(1) > 0.5)[0]
    top, bottom = (rows.min(), rows.max()) if len(rows) else (0, h - 1)
    t = np.clip((np.arange(h, dtype=np.float32) - top) / max(bottom - top, 1), 0, 1)
    grad = rng.uniform(0.3, 1.0) + (1 - rng.uniform(0.3, 1.0)) * t  # brighter towards the base
    col = [np.array([1.0, 0.72, 0.38]), np.array([1.0, 0.9, 0.75]), np.array([0.8, 0.9, 1.0])]
    light = col[int(rng.integers(3))].astype(np.float32) * rng.uniform(0.5, 1.1)
    lit = np.clip(day, 0, 1) * light * (grad[:, None] * mask)[..., None]
    for b in boxes[classes == 0]:
        sl = _box_slices(b, h, w)
        if sl is not None:
            lit[sl] *= rng.uniform(0.05, 0.35)  # the glass does not take the floodlight
    return np.maximum(out, lit)


def projection_mapping(
    out: np.ndarray, day: np.ndarray, boxes: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """A festival projection over the facade: bright saturated patterns (stripes, rings,
    checks, blobs of colour) thrown onto the hull of the boxes, or onto the whole crop when
    there are fewer than 3. The light is reflected by the day texture, so the windows show only
    as a change of albedo under patterns whose edges are stronger than theirs."""
    h, w = out.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    mask = soft_hull(boxes, (h, w), 0.6, 0.2) if len(boxes) >= 3 else np.ones((h, w), np.float32)
    scale = max(h, w)
    pattern = np.zeros((h, w, 3), np.float32)
    for _ in range(int(rng.integers(2, 5))):
        kind = int(rng.integers(4))
        hue = np.clip(np.eye(3, dtype=np.float32)[rng.integers(3)] + rng.uniform(0, 0.8, 3), 0, 1)
        period = rng.uniform(0.04, 0.3) * scale
        if kind == 0:  # stripes at any angle
            a = rng.uniform(0, np.pi)
            v = np.cos(2 * np.pi * (xx * np.cos(a) + yy * np.sin(a)) / period + rng.uniform(0, 6))
        elif kind == 1:  # rings about a point
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            v = np.cos(2 * np.pi * np.hypot(xx - cx, yy - cy) / period)
        elif kind == 2:  # checks
            v = np.sign(np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period))
        else:  # a blob of colour
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.1, 0.4) * scale
            v = 2 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r)) - 1
        hard = rng.random() < 0.5  # hard-edged (a graphic) or soft (a gradient)
        v = (v > 0).astype(np.float32) if hard else (v + 1) / 2
        pattern += v[..., None] * hue
    gain = rng.uniform(0.6, 1.4)
    light = np.clip(pattern, 0, 1.5) * gain * mask[..., None]
    return out * (1 - 0.7 * mask[..., None]) + light * (0.25 + 0.75 * np.clip(day, 0, 1))


def night_augment_extended(
    img: np.ndarray,
    boxes: np.ndarray,
    classes: np.ndarray,
    rng: np.random.Generator,
    night: NightRendering | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The night rendering plus what night failures show: reflections of lit facades in water,
    lamp rows, glare and light projected on walls, lit signs and doors, dark unlit windows, and
    with ``night.shop_fronts`` lit shop windows on the ground floor (off by default: the runs
    so far trained without it); with ``night.low_light`` half the renderings become an
    auto-exposed noisy capture (``low_light_capture``); with ``night.floodlit`` a third of them
    light the facade from below (``floodlit_facade``); with ``night.projection`` a quarter of
    them are under a festival projection (``projection_mapping``). Only these four fields of
    ``night`` are read (None: all off). Returns the image and which boxes stay visible (not
    under water)."""
    night = night or NightRendering()
    h, w = img.shape[:2]
    classes = np.zeros(len(boxes), np.int64) if classes is None else classes
    lit = np.zeros(len(boxes), bool)
    out = night_augment(img, boxes, rng, lit)
    # dark unlit windows: glass darker than the wall
    dark = (classes == 0) & ~lit & (rng.random(len(boxes)) < rng.uniform(0.2, 0.8))
    for b in boxes[dark]:
        sl = _box_slices(b, h, w)
        if sl is not None:
            out[sl] *= rng.uniform(0.2, 0.6)
    # lit signs (saturated emissive colour) and shop fronts (doors: bright warm)
    for b, c in zip(boxes, classes):
        sl = _box_slices(b, h, w)
        if sl is None or c == 0 or rng.random() < 0.3:
            continue
        if c == 2:  # sign
            col = np.eye(3, dtype=np.float32)[rng.integers(3)] * 0.6 + rng.uniform(0.1, 0.5, 3)
            tex = np.clip(img[sl], 0, 1).mean(2, keepdims=True)
            out[sl] = np.maximum(out[sl], col * (0.4 + 0.6 * tex) * rng.uniform(0.6, 1.0))
        else:  # door / shop front / arch
            warm = np.array([1.0, rng.uniform(0.7, 0.95), rng.uniform(0.4, 0.7)], np.float32)
            out[sl] = np.maximum(out[sl], warm * (0.3 + 0.7 * img[sl]) * rng.uniform(0.5, 1.0))
    if night.shop_fronts and len(boxes) and rng.random() < 0.5:  # lit shop windows at street level
        shop = ground_floor(boxes, classes) & ~lit & ~dark & (rng.random(len(boxes)) < 0.7)
        out = lit_shop_fronts(out, img, boxes, shop, rng)
    if night.floodlit and rng.random() < 0.33:
        out = floodlit_facade(out, img, boxes, classes, rng)
    if night.projection and rng.random() < 0.25:
        out = projection_mapping(out, img, boxes, rng)
    if rng.random() < 0.5:
        out = lamps_and_projections(out, rng)
    keep = np.ones(len(boxes), bool)
    if rng.random() < 0.25:
        out, yh = water_reflection(np.clip(out, 0, 1), rng)
        keep = (boxes[:, 1] + boxes[:, 3]) / 2 < yh if len(boxes) else keep
    if night.low_light and rng.random() < 0.5:
        out = low_light_capture(np.clip(out, 0, 1), rng)
    return np.clip(out, 0, 1).astype(np.float32), keep


def day_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness / contrast / saturation jitter on a float RGB image."""
    b = rng.uniform(0.7, 1.3)
    c = rng.uniform(0.7, 1.3)
    s = rng.uniform(0.6, 1.4)
    g = img.mean(axis=2, keepdims=True)
    img = g + (img - g) * s
    m = img.mean()
    img = (img - m) * c + m
    return np.clip(img * b, 0, 1).astype(np.float32)


def random_crop(
    sample: Sample,
    crop: int,
    rng: np.random.Generator,
    scale_range: tuple[float, float] = (0.55, 2.2),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random scaled crop (crop x crop) with flip; float image [0,1], boxes and their classes."""
    img, boxes = sample.image, sample.boxes
    classes = sample.classes if sample.classes is not None else np.zeros(len(boxes), np.int64)
    h, w = img.shape[:2]
    s = math.exp(rng.uniform(math.log(scale_range[0]), math.log(scale_range[1])))
    sw, sh = w * s, h * s
    # choose top-left of the crop in the scaled image (allow slight padding)
    ox = rng.uniform(min(0.0, sw - crop), max(0.0, sw - crop))
    oy = rng.uniform(min(0.0, sh - crop), max(0.0, sh - crop))
    flip = rng.random() < 0.5
    # map: x' = s*(x+0.5) - 0.5 - ox  (pixel-centre convention)
    a = s
    tx = 0.5 * s - 0.5 - ox
    ty = 0.5 * s - 0.5 - oy
    if flip:
        M = np.array([[-a, 0, crop - 1 - tx], [0, a, ty]], np.float32)
    else:
        M = np.array([[a, 0, tx], [0, a, ty]], np.float32)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.warpAffine(img, M, (crop, crop), flags=interp, borderMode=cv2.BORDER_CONSTANT)
    out = out.astype(np.float32) / 255.0
    if len(boxes):
        b = boxes.copy()
        x0 = (b[:, 0] + 0.5) * s - 0.5 - ox
        x1 = (b[:, 2] + 0.5) * s - 0.5 - ox
        y0 = (b[:, 1] + 0.5) * s - 0.5 - oy
        y1 = (b[:, 3] + 0.5) * s - 0.5 - oy
        if flip:
            x0, x1 = crop - 1 - x1, crop - 1 - x0
        nb = np.stack([x0, y0, x1, y1], 1)
        area = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        cb = np.clip(nb, -0.5, crop - 0.5)
        carea = np.clip(cb[:, 2] - cb[:, 0], 0, None) * np.clip(cb[:, 3] - cb[:, 1], 0, None)
        keep = (carea >= 0.5 * area) & ((cb[:, 2] - cb[:, 0]) >= 2) & ((cb[:, 3] - cb[:, 1]) >= 2)
        nb, nc = cb[keep], classes[keep]
    else:
        nb, nc = np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    return out, nb.astype(np.float32), nc


# ----------------------------------------------------------------------------- targets
def make_targets(
    boxes: np.ndarray,
    size: int,
    alpha: float = 0.54,
    classes: np.ndarray | None = None,
    n_classes: int = 1,
) -> dict[str, np.ndarray]:
    """CenterNet/TTF targets on a (size/4)^2 grid: heat (elliptic Gaussians, 1 at centres; one
    (g,g) map, or (C,g,g) when n_classes > 1), regression targets (log w, log h, dx, dy) and
    weights in each box's Gaussian core (shared by the classes)."""
    g = size // STRIDE
    heat = np.zeros((g, g) if n_classes == 1 else (n_classes, g, g), np.float32)
    reg = np.zeros((4, g, g), np.float32)
    wgt = np.zeros((g, g), np.float32)
    if len(boxes) == 0:
        return {"heat": heat, "reg": reg, "wgt": wgt}
    classes = np.zeros(len(boxes), np.int64) if classes is None else np.asarray(classes)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2
    bw = (boxes[:, 2] - boxes[:, 0]) / STRIDE
    bh = (boxes[:, 3] - boxes[:, 1]) / STRIDE
    u = (cx + 0.5) / STRIDE - 0.5
    v = (cy + 0.5) / STRIDE - 0.5
    iu = np.clip(np.floor(u + 0.5), 0, g - 1)
    iv = np.clip(np.floor(v + 0.5), 0, g - 1)
    sx = np.maximum(alpha * bw / 6, 0.4)
    sy = np.maximum(alpha * bh / 6, 0.4)
    X = np.arange(g, dtype=np.float32)
    ex = np.exp(-((X[None, :] - iu[:, None]) ** 2) / (2 * sx[:, None] ** 2))  # (K, g)
    ey = np.exp(-((X[None, :] - iv[:, None]) ** 2) / (2 * sy[:, None] ** 2))
    hk = ey[:, :, None] * ex[:, None, :]  # (K, g, g)
    all_heat = hk.max(0)
    arg = hk.argmax(0)
    # centre cells hold exactly 1 (positives of the focal loss)
    all_heat[iv.astype(int), iu.astype(int)] = 1.0
    core = all_heat > 0.3
    if n_classes == 1:
        heat = all_heat
    else:
        for c in np.unique(classes):
            m = classes == c
            heat[c] = hk[m].max(0)
            heat[c][iv[m].astype(int), iu[m].astype(int)] = 1.0
    heat = all_heat if n_classes == 1 else heat
    reg[0] = np.log(np.maximum(bw, 0.25))[arg]
    reg[1] = np.log(np.maximum(bh, 0.25))[arg]
    reg[2] = u[arg] - X[None, :]
    reg[3] = v[arg] - X[:, None]
    wgt = np.where(core, all_heat, 0.0).astype(np.float32)
    return {"heat": heat, "reg": reg, "wgt": wgt}


class PseudoLabels:
    """A teacher's confident windows as extra labels of the crops whose window labels are
    incomplete (LabelMeFacade): found on the day crop before any night rendering, so that the
    night rendering lights them and the student learns them by night too. ``detect(crop)``
    gives (K, 4) boxes and (K,) scores of windows in crop pixels."""

    def __init__(self, detect: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                 threshold: float, max_iou: float = 0.3):  # fmt: skip
        self.detect, self.threshold, self.max_iou = detect, float(threshold), float(max_iou)

    @classmethod
    def from_file(cls, path: Path, threshold: float | None = None) -> PseudoLabels:
        """A WindowDetector checkpoint as the teacher (threshold None: its calibrated one)."""
        from .detector import WindowDetector

        det = WindowDetector.from_file(path, base_size=None, flip_scales=(), device="cpu")
        thr = det.score_threshold if threshold is None else float(threshold)

        def detect(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
            boxes, scores, cls = det.detect_single(u8, 1.0, thr, with_classes=True)
            win = cls == 0
            return boxes[win], scores[win]

        return cls(detect, thr)

    def extra(self, img: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """(K, 4) float32 teacher windows at or above the threshold that overlap no label box
        by IoU ``max_iou`` or more (img: a float [0, 1] crop, boxes: its labels)."""
        from .evaluate import box_iou

        found, scores = self.detect(img)
        found = np.asarray(found, np.float32).reshape(-1, 4)[np.asarray(scores) >= self.threshold]
        if len(found) and len(boxes):
            found = found[box_iou(found, np.asarray(boxes, np.float32)).max(1) < self.max_iou]
        return found


def make_batch(
    samples: list[Sample],
    batch: int,
    crop: int,
    rng: np.random.Generator,
    n_classes: int = 1,
    *,
    night: NightRendering | None = None,
    sample_p: np.ndarray | None = None,
    pseudo: PseudoLabels | None = None,
) -> dict[str, torch.Tensor]:
    """Sample a training batch of augmented crops with their targets.

    ``cmask`` (B,C) marks the classes each crop's dataset labels (a LabelMeFacade crop says
    nothing about signs, so its sign channel gets no loss). ``sample_p`` (N,) draws the images
    with these probabilities instead of uniformly; ``night`` (None: the defaults) says which
    share of the crops is rendered at night and how (``NightRendering``). ``pseudo`` adds a
    teacher's windows to the labels of crops whose labels are incomplete (``PseudoLabels``)."""
    night = night or NightRendering()
    imgs, heats, regs, wgts, cmask = [], [], [], [], []
    for _ in range(batch):
        i = rng.integers(len(samples)) if sample_p is None else rng.choice(len(samples), p=sample_p)
        s = samples[i]
        img, boxes, classes = random_crop(s, crop, rng)
        if pseudo is not None and not s.complete:  # (no random draw: the batches stay the same)
            more = pseudo.extra(img, boxes)
            boxes = np.concatenate([boxes, more]).astype(np.float32)
            classes = np.concatenate([classes, np.zeros(len(more), classes.dtype)])
        if rng.random() < night.p_night:
            if night.extended:
                img, keep = night_augment_extended(img, boxes, classes, rng, night)
                boxes, classes = boxes[keep], classes[keep]
            else:
                img = night_augment(img, boxes, rng)
        else:
            img = day_jitter(img, rng)
        known = classes < n_classes  # a single-class detector learns windows only
        boxes, classes = boxes[known], classes[known]
        t = make_targets(boxes, crop, classes=classes, n_classes=n_classes)
        imgs.append(img.transpose(2, 0, 1))
        heats.append(t["heat"])
        regs.append(t["reg"])
        wgts.append(t["wgt"])
        m = np.zeros(n_classes, np.float32)
        m[[c for c in s.labelled if c < n_classes]] = 1.0
        cmask.append(m)
    heat = torch.from_numpy(np.stack(heats))
    return {
        "image": torch.from_numpy(np.stack(imgs)),
        "heat": heat[:, None] if n_classes == 1 else heat,
        "reg": torch.from_numpy(np.stack(regs)),
        "wgt": torch.from_numpy(np.stack(wgts))[:, None],
        "cmask": torch.from_numpy(np.stack(cmask))[:, :, None, None],
    }


def loss_fn(out: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Penalty-reduced focal loss on the class heatmaps (only the classes each crop's labels
    annotate, ``cmask``) + weighted L1 on size and offset."""
    gt = batch["heat"]
    nc = gt.shape[1]
    logit = out[:, :nc]
    cm = batch.get("cmask")
    cm = torch.ones_like(gt[:, :, :1, :1]) if cm is None else cm
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = (gt >= 1.0).float() * cm
    npos = pos.sum().clamp(min=1.0)
    lpos = -(F.logsigmoid(logit)) * (1 - p) ** 2 * pos
    lneg = -(F.logsigmoid(-logit)) * p**2 * (1 - gt) ** 4 * (1 - pos) * cm
    heat_loss = (lpos.sum() + lneg.sum()) / npos
    w = batch["wgt"]
    wsum = w.sum().clamp(min=1e-3)
    reg = batch["reg"]
    size_loss = ((out[:, nc : nc + 2] - reg[:, 0:2]).abs() * w).sum() / wsum
    off_loss = ((out[:, nc + 2 : nc + 4] - reg[:, 2:4]).abs().clamp(max=3.0) * w).sum() / wsum
    total = heat_loss + size_loss + off_loss
    return {"total": total, "heat": heat_loss, "size": size_loss, "offset": off_loss}


# ----------------------------------------------------------------------------- checkpoint
def save_checkpoint(
    path: Path, model: torch.nn.Module, meta: dict, classes: list[str] | None = None
) -> None:
    """Save an fp16 state_dict + config + meta (+ ``classes``, the heatmap channels' names)
    atomically (temp file + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {
        k: (v.half() if v.is_floating_point() else v).cpu().clone()
        for k, v in model.state_dict().items()
    }
    ckpt = {"state_dict": sd, "config": model.config, "meta": meta}
    if classes is not None:
        ckpt["classes"] = list(classes)
    _atomic_save(ckpt, path)


def _atomic_save(obj: dict, path: Path) -> None:
    """torch.save through a temp file and os.replace."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def resume_path(out: Path) -> Path:
    """The full training state file beside a checkpoint (``NAME.resume.pt``)."""
    return Path(out).with_name(Path(out).name.replace(".pt", "") + ".resume.pt")


class EMA:
    """Exponential moving average of a model's parameters and buffers."""

    def __init__(self, model: torch.nn.Module, decay: float = 0.998):
        self.model = copy.deepcopy(model).eval()
        self.decay = decay
        self.n = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Blend the current weights into the average (warm-up on the decay)."""
        self.n += 1
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for e, m in zip(self.model.state_dict().values(), model.state_dict().values()):
            if e.is_floating_point():
                e.mul_(d).add_(m.detach(), alpha=1 - d)
            else:
                e.copy_(m)


# ----------------------------------------------------------------------------- training
SET_NAMES = {"labelmefacade": "LabelMeFacade", "spb": "SPB facades (CC0)"}


def weights_licence(train_sets: list[str], init_licence: str | None = None) -> str:
    """The licence line of weights trained on ``train_sets`` (keys of ``SET_NAMES``), from
    weights whose licence line is ``init_licence`` (None: from scratch): LabelMeFacade's
    non-commercial terms pass to every weight trained on it, or from weights that were."""
    names = ", ".join(SET_NAMES.get(k, k) for k in train_sets)
    inherited = init_licence is not None and "non-commercial" in init_licence.lower()
    if "labelmefacade" in train_sets or inherited:
        via = "" if "labelmefacade" in train_sets else ", from weights trained on LabelMeFacade"
        return f"Trained on {names}{via}: non-commercial research use only."
    return f"Trained on {names}" + (f", from weights: {init_licence}" if init_licence else ".")


def initial_model(
    init: Path | None,
    config: dict | None,
    meta_extra: dict | None,
    n_classes: int = 1,
    backbone_weights: Path | None = None,
) -> tuple[torch.nn.Module, dict]:
    """A fresh WindowNet, or the weights of an earlier checkpoint (recorded in the meta).

    A single-class (window) checkpoint warm-starts a multi-class one: the window heatmap and
    box channels are copied, the other class channels start fresh. A fresh model with a
    pretrained backbone (``arch: aliked-frozen``) reads it from ``backbone_weights``."""
    if init is None:
        cfg = dict(config or DEFAULT_CONFIG)
        if n_classes != 1:
            cfg["n_classes"] = n_classes
        model = build_model(cfg)
        if backbone_weights is not None:
            model.load_backbone(backbone_weights)
            meta_extra = {**(meta_extra or {}), "backbone_weights": str(backbone_weights)}
        return model, dict(meta_extra or {})
    ckpt = torch.load(init, map_location="cpu", weights_only=False)
    cfg = dict(ckpt.get("config") or DEFAULT_CONFIG)
    old_nc = int(cfg.get("n_classes", 1))
    cfg["n_classes"] = n_classes
    if n_classes == 1:
        cfg.pop("n_classes")
    model = build_model(cfg)
    sd = {k: v.float() for k, v in ckpt["state_dict"].items()}
    if old_nc != n_classes:
        fresh = model.state_dict()
        last = f"head.{len(model.head) - 1}"
        for key in (f"{last}.weight", f"{last}.bias"):
            old, new = sd[key], fresh[key].clone()
            k = min(old_nc, n_classes)
            new[:k] = old[:k]
            new[n_classes:] = old[old_nc:]
            sd[key] = new
        logger.info("warm start: %d -> %d class channels", old_nc, n_classes)
    model.load_state_dict(sd)
    prev = ckpt.get("meta", {})
    logger.info("Continuing from %s (%s steps)", init, prev.get("steps"))
    extra = {
        "init": str(init),
        "init_steps": prev.get("steps"),
        "init_licence": prev.get("licence"),
    }
    return model, {**(meta_extra or {}), **extra, "init_elapsed_s": prev.get("elapsed_s")}


def learning_rate(lr: float, step: int, frac: float, warmup: int = 100) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 2% at ``frac`` = 1."""
    return lr * min(1.0, (step + 1) / warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))


def train_step(
    model: torch.nn.Module, opt: torch.optim.Optimizer, ema: EMA, batch: dict
) -> dict[str, float]:
    """One optimiser step on a batch (gradient clipped at 10); the EMA follows. Losses."""
    losses = loss_fn(model(batch["image"]), batch)
    opt.zero_grad(set_to_none=True)
    losses["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    ema.update(model)
    return {k: float(v.detach()) for k, v in losses.items()}


def train(
    samples: list[Sample],
    out: Path,
    minutes: float = 65.0,
    max_steps: int | None = None,
    batch: int = 16,
    crop: int = 256,
    lr: float = 2e-3,
    seed: int = 0,
    ckpt_minutes: float = 3.0,
    config: dict | None = None,
    log_every: int = 20,
    meta_extra: dict | None = None,
    init: Path | None = None,
    classes: list[str] | None = None,
    resume: Path | None = None,
    ckpt_steps: int | None = None,
    deadline: float | None = None,
    device: str | None = "cpu",
    night: NightRendering | None = None,
    stop_step: int | None = None,
    sample_p: np.ndarray | None = None,
    teacher: Path | None = None,
    pseudo_threshold: float | None = None,
    backbone_weights: Path | None = None,
) -> dict:
    """Train for `minutes` wall clock (or `max_steps`), checkpointing EMA weights to `out`.

    With ``init``, training continues from the weights of an earlier checkpoint. ``classes``
    (names from BOX_CLASSES, window first) makes a multi-class detector. Every checkpoint
    also writes the full state (model, EMA, optimiser, RNG, step, elapsed time) to
    ``resume_path(out)``; ``resume`` continues such a state where it stopped (same schedule).
    ``deadline`` (epoch seconds) stops the run early with a checkpoint; ``ckpt_steps``
    checkpoints every N steps besides every ``ckpt_minutes``; ``stop_step`` stops (with a
    checkpoint) at that step without changing the schedule. ``sample_p`` weights the images
    a batch draws (see ``dataset_shares``). ``night`` says how crops are rendered at night
    (None: ``NightRendering()``); the resume state stores it, and a resumed run uses the stored
    one (``resumed_night``: given options that differ are refused, InputError). ``teacher``
    (a checkpoint) labels the windows that incomplete labels miss (``PseudoLabels``, at
    ``pseudo_threshold``; None: the teacher's own); a resumed run keeps its state's teacher.
    ``config`` chooses a fresh model's architecture (``model.build_model``); one with a
    pretrained backbone reads it from ``backbone_weights``.
    """
    classes = list(classes or ["window"])
    n_classes = len(classes) if classes != ["window"] else 1
    dev = resolve_device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    state = torch.load(resume, map_location="cpu", weights_only=False) if resume else None
    if state is not None:
        night = resumed_night(resume, stored_night(state), night)
        classes, n_classes = state["classes"], len(state["classes"])
        n_classes = 1 if classes == ["window"] else n_classes
        model = build_model(state["config"])
        model.load_state_dict(state["model"])
        meta_extra = {**state["meta_extra"], **(meta_extra or {})}
        minutes, max_steps = state["minutes"], state["max_steps"]
        lr, batch, crop = state["lr"], state["batch"], state["crop"]
        if "pseudo" in state:  # (an older state stores none: the teacher given, as for night)
            given, stored = teacher, state["pseudo"] or {}
            teacher = Path(stored["teacher"]) if stored else None
            pseudo_threshold = stored.get("threshold")
            if given is not None and Path(given) != teacher:
                logger.warning("%s: resuming with its stored teacher %s", resume, teacher)
        logger.info("Resuming %s at step %d (%.1f min)", resume, state["step"],
                    state["elapsed_s"] / 60)  # fmt: skip
    else:
        night = night or NightRendering()
        model, meta_extra = initial_model(init, config, meta_extra, n_classes, backbone_weights)
    model.to(dev)
    pseudo, pseudo_state = None, None
    if teacher is not None:
        pseudo = PseudoLabels.from_file(Path(teacher), pseudo_threshold)
        pseudo_state = {"teacher": str(teacher), "threshold": pseudo.threshold}
        logger.info("Pseudo-labels of incomplete crops: %s at %.3f", teacher, pseudo.threshold)
    nparam = sum(p.numel() for p in model.parameters())
    logger.info("%s %s, %.2f M params, classes %s, on %s", type(model).__name__, model.config,
                nparam / 1e6, classes, dev)  # fmt: skip
    opt = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=1e-4
    )
    ema = EMA(model)
    budget = minutes * 60.0
    t0 = last_ckpt = time.time()
    history: list[list[float]] = []
    step, run_loss = 0, None
    if state is not None:
        opt.load_state_dict(state["opt"])
        ema.model.load_state_dict(state["ema"])
        ema.n = state["ema_n"]
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        step, history, run_loss = state["step"], state["history"], state["run_loss"]
        t0 -= state["elapsed_s"]  # the schedule continues on the total training time

    def meta(done: bool) -> dict:
        return {
            "steps": step,
            "elapsed_s": round(time.time() - t0, 1),
            "batch": batch,
            "crop": crop,
            "lr": lr,
            "seed": seed,
            "params": nparam,
            "final": done,
            "loss_history": history[-200:],
            "licence": weights_licence(
                meta_extra.get("train_sets", ["labelmefacade"]), meta_extra.get("init_licence")
            ),
            "classes": classes,
            "extended_night": night.extended,
            **{f: getattr(night, f) for f in NIGHT_SUBOPTIONS},
            "p_night": night.p_night,
            "pseudo": pseudo_state,
            **meta_extra,
        }

    def checkpoint(done: bool) -> None:
        save_checkpoint(out, ema.model, meta(done), classes)
        full = {
            "model": {k: v.cpu() for k, v in model.state_dict().items()},
            "ema": {k: v.cpu() for k, v in ema.model.state_dict().items()},
            "ema_n": ema.n, "opt": opt.state_dict(), "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(), "step": step, "history": history,
            "run_loss": run_loss, "elapsed_s": time.time() - t0, "config": model.config,
            "classes": classes, "meta_extra": meta_extra, "minutes": minutes,
            "max_steps": max_steps, "lr": lr, "batch": batch, "crop": crop,
            "night": dataclasses.asdict(night), "pseudo": pseudo_state,
        }  # fmt: skip
        _atomic_save(full, resume_path(out))

    def more() -> bool:
        if deadline is not None and time.time() >= deadline:
            return False
        if stop_step is not None and step >= stop_step:
            return False
        return (step < max_steps) if max_steps is not None else (time.time() - t0 < budget)

    model.train()
    while more():
        elapsed = time.time() - t0
        frac = min(step / max_steps, 1.0) if max_steps else min(elapsed / budget, 1.0)
        cur_lr = learning_rate(lr, step, frac)
        for gparam in opt.param_groups:
            gparam["lr"] = cur_lr
        b = make_batch(
            samples, batch, crop, rng, n_classes, night=night, sample_p=sample_p, pseudo=pseudo
        )
        b = {k: v.to(dev) for k, v in b.items()}
        losses = train_step(model, opt, ema, b)
        step += 1
        lv = losses["total"]
        run_loss = lv if run_loss is None else 0.95 * run_loss + 0.05 * lv
        if step % log_every == 0:
            history.append([step, round(time.time() - t0, 1), round(run_loss, 4)])
            logger.info(
                "step %d  %.1f min  lr %.2e  loss %.3f (heat %.3f size %.3f off %.3f)  avg %.3f",
                step, (time.time() - t0) / 60, cur_lr, lv, losses["heat"], losses["size"],
                losses["offset"], run_loss,
            )  # fmt: skip
        if time.time() - last_ckpt >= ckpt_minutes * 60 or (ckpt_steps and step % ckpt_steps == 0):
            checkpoint(False)
            last_ckpt = time.time()
            logger.info("checkpoint -> %s (step %d)", out, step)
    checkpoint((step >= max_steps) if max_steps is not None else (time.time() - t0 >= budget))
    logger.info("final checkpoint -> %s (%d steps, %.1f min)", out, step, (time.time() - t0) / 60)
    return {"steps": step, "elapsed_s": time.time() - t0, "history": history}


def calibrate(
    weights: Path,
    data: Path,
    names: list[str],
    out_json: Path | None = None,
    beta: float = 4.0,
    flip_scales: tuple[float, ...] = (),
) -> dict:
    """Evaluate on validation names, choose the recall-favouring operating threshold (max
    F_beta at IoU 0.5, ×1+×2; beta 4 as labels are incomplete) and store it in the checkpoint.

    The checkpoint's inference mode mirrors the image at ``flip_scales`` (default none: the
    plain mode, as shipped); with flip scales the plain mode is calibrated too, so a conf that
    turns mirroring off gets its own threshold.
    """
    from .detector import WindowDetector, detect, inference_mode
    from .evaluate import choose_threshold, evaluate_detections, split_labelme_day_night
    from .labelme import label_path, read_label_boxes, read_rgb

    gts = {n: read_label_boxes(label_path(data, n)) for n in names}
    images = {n: read_rgb(Path(data) / "images" / n) for n in names}
    modes = [tuple(flip_scales)] + ([()] if flip_scales else [])
    results = {}
    for flips in modes:
        det = WindowDetector.from_file(weights, flip_scales=flips)
        preds = {}
        t_total = 0.0
        for n in names:
            t = time.time()
            preds[n] = detect(images[n], det, scales=(1.0, 2.0), score_threshold=0.02)
            t_total += time.time() - t
        thr = choose_threshold(preds, gts, beta=beta)
        res = {"score_threshold": thr, "beta": beta}
        res["time_per_image_s"] = t_total / max(len(names), 1)
        res["flip_scales"] = list(det.flip_scales)
        for part, sub in split_labelme_day_night(list(names)).items():
            if not sub:
                continue
            r = evaluate_detections({k: preds[k] for k in sub}, {k: gts[k] for k in sub}, thr)
            res[part] = {"ap50": r["ap50"], "recall50": r["recall50"], "n_images": len(sub),
                         "n_gt": r["n_gt"], "recall_all": r["recall_all"]}  # fmt: skip
        results[inference_mode(flips)] = res
    res = {**results[inference_mode(modes[0])], "modes": results}
    ckpt = torch.load(weights, map_location="cpu", weights_only=False)
    ckpt["score_threshold"] = res["score_threshold"]
    ckpt["flip_scales"] = list(modes[0])
    ckpt["score_thresholds"] = {k: r["score_threshold"] for k, r in results.items()}
    ckpt["meta"]["validation"] = res
    tmp = Path(str(weights) + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, weights)
    if out_json:
        Path(out_json).write_text(json.dumps(res, indent=1))
    logger.info("calibration: %s", json.dumps(res))
    return res


def calibrate_sets(
    weights: Path,
    val_sets: list[tuple[Path, list[str], str]],
    out_json: Path | None = None,
    beta: float = 4.0,
    per_class: bool = True,
) -> dict:
    """Choose the operating threshold on val sets (root, image stems, label format): max F_beta
    of windows at IoU 0.5 pooled over the sets (×1+×2), stored in the checkpoint with per-set,
    per-class AP50 / recall50 in its meta; with ``per_class``, each other class with at least
    ``MIN_CLASS_GT`` val boxes gets its own max-F_beta threshold (the rest: the windows')."""
    from .datasets import label_file, read_labels
    from .detector import WindowDetector, detect
    from .evaluate import choose_threshold, evaluate_detections

    det = WindowDetector.from_file(weights, flip_scales=())
    preds, gts, tag = {}, {}, {}
    t_total = 0.0
    for root, stems, fmt in val_sets:
        by_stem = {p.stem: p for p in (Path(root) / "images").iterdir()}
        for st in stems:
            img = read_rgb_file(by_stem[st])
            b, c = read_labels(label_file(Path(root) / "labels", st, fmt), fmt, img.shape)
            t = time.time()
            pb, ps, pc = detect(img, det, (1.0, 2.0), score_threshold=0.02, return_classes=True)
            t_total += time.time() - t
            key = f"{Path(root).name}/{st}"
            preds[key], gts[key], tag[key] = (pb, ps, pc), (b, c), Path(root).name
    n = max(len(preds), 1)

    def of_class(k: int) -> tuple[dict, dict]:
        p = {key: (v[0][v[2] == k], v[1][v[2] == k]) for key, v in preds.items()}
        g = {key: v[0][v[1] == k] for key, v in gts.items()}
        return p, g

    pw, gw = of_class(0)
    thr = choose_threshold(pw, gw, beta=beta)
    thrs = {cname: thr for cname in det.classes}
    for k, cname in enumerate(det.classes[1:], 1):
        p, g = of_class(k)
        if per_class and sum(len(v) for v in g.values()) >= MIN_CLASS_GT:
            thrs[cname] = choose_threshold(p, g, beta=beta)
    res: dict = {"score_threshold": thr, "beta": beta, "time_per_image_s": t_total / n}
    res["class_thresholds"] = thrs
    for ds in sorted(set(tag.values())):
        res[ds] = {}
        for k, cname in enumerate(det.classes):
            p, g = of_class(k)
            keys = [key for key in gts if tag[key] == ds]
            if not sum(len(g[key]) for key in keys):
                continue
            r = evaluate_detections({q: p[q] for q in keys}, {q: g[q] for q in keys}, thrs[cname])
            res[ds][cname] = {"ap50": r["ap50"], "recall50": r["recall50"], "n_gt": r["n_gt"]}
    ckpt = torch.load(weights, map_location="cpu", weights_only=False)
    ckpt["score_threshold"] = thr
    ckpt["flip_scales"] = []
    ckpt["score_thresholds"] = {"plain": thr}
    ckpt["class_thresholds"] = {"plain": thrs}
    ckpt["meta"]["validation"] = res
    _atomic_save(ckpt, Path(weights))
    if out_json:
        Path(out_json).write_text(json.dumps(res, indent=1))
    logger.info("calibration: %s", json.dumps(res))
    return res


def dataset_shares(sizes: list[int], share0: float | None) -> np.ndarray | None:
    """Per-image draw probabilities giving the first of several datasets (sizes, in sample
    order) the share ``share0`` of the crops and the others the rest in proportion to size."""
    if share0 is None or len(sizes) < 2:
        return None
    if not 0.0 < share0 < 1.0:
        raise ValueError(f"dataset share must lie in (0, 1), got {share0}")
    rest = sum(sizes[1:])
    per = [share0 / sizes[0]] + [(1 - share0) / rest] * (len(sizes) - 1)
    return np.concatenate([np.full(n, q) for n, q in zip(sizes, per)])


def read_rgb_file(path: Path) -> np.ndarray:
    """Read an image as RGB uint8 (ValueError naming the file when unreadable)."""
    from .labelme import read_rgb

    return read_rgb(path)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="LabelMeFacade root")
    ap.add_argument("--spb", type=Path, default=None, help="SPB facades root (YOLO labels)")
    ap.add_argument("--classes", default="window",
                    help="comma list, a prefix of " + ",".join(BOX_CLASSES))  # fmt: skip
    ap.add_argument("--resume", type=Path, default=None, help="continue a NAME.resume.pt state")
    ap.add_argument("--ckpt-steps", type=int, default=None, help="also checkpoint every N steps")
    ap.add_argument("--until", default=None, help="stop (with a checkpoint) at HH:MM UTC")
    ap.add_argument(
        "--stop-step", type=int, default=None, help="stop (with a checkpoint) at step N"
    )
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:0 ... (None: auto)")
    # the night options default to None: on --resume an absent one means "as the state stores"
    ap.add_argument(
        "--extended-night",
        action="store_true",
        default=None,
        help="water reflections, lamps, lit signs/shop fronts, dark windows",
    )
    ap.add_argument(
        "--shop-fronts",
        action="store_true",
        default=None,
        help="with --extended-night: also light ground-floor windows as shop windows",
    )
    ap.add_argument(
        "--low-light",
        action="store_true",
        default=None,
        help="with --extended-night: half the night crops as noisy auto-exposed captures",
    )
    ap.add_argument(
        "--floodlit",
        action="store_true",
        default=None,
        help="with --extended-night: a third of the night crops as facades floodlit from below",
    )
    ap.add_argument(
        "--projection",
        action="store_true",
        default=None,
        help="with --extended-night: a quarter of the night crops under a festival projection",
    )
    ap.add_argument(
        "--p-night",
        type=float,
        default=None,
        help="share of the crops rendered at night (default 0.5; on --resume: as stored)",
    )
    ap.add_argument(
        "--lmf-share",
        type=float,
        default=None,
        help="share of the crops drawn from LabelMeFacade (default: in proportion to images)",
    )
    ap.add_argument("--out", type=Path, required=True, help="output checkpoint (.pt)")
    ap.add_argument("--minutes", type=float, default=65.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--steps", type=int, default=None, help="stop after N steps (overrides minutes)"
    )
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt-minutes", type=float, default=3.0)
    ap.add_argument("--max-images", type=int, default=None, help="train on the first N only")
    ap.add_argument("--split", type=Path, default=None, help="split JSON (default: committed)")
    ap.add_argument("--no-calibrate", action="store_true")
    ap.add_argument("--calibrate-only", action="store_true")
    ap.add_argument("--beta", type=float, default=4.0, help="F_beta for the operating threshold")
    ap.add_argument(
        "--one-threshold",
        action="store_true",
        help="multi-class: the windows' threshold for every class (else one per class)",
    )
    ap.add_argument("--init", type=Path, default=None, help="continue from this checkpoint")
    ap.add_argument(
        "--frozen-aliked",
        type=Path,
        default=None,
        help="ALIKED weights (.pth, e.g. aliked-n16.pth): a fresh model on ALIKED's frozen "
        "blocks with a trained neck and head, instead of WindowNet",
    )
    ap.add_argument(
        "--pseudo-teacher",
        type=Path,
        default=None,
        help="a checkpoint whose confident windows label what LabelMeFacade's labels miss",
    )
    ap.add_argument(
        "--pseudo-threshold",
        type=float,
        default=None,
        help="the teacher's score a pseudo-label needs (default: its calibrated threshold)",
    )
    ap.add_argument(
        "--flip-scales",
        default="",
        help="scales at which the mirrored image is averaged in at inference (comma list; "
        "default none, the shipped plain mode)",
    )
    ap.add_argument("--debug", action="store_true", help="a bad input raises (its traceback)")
    args = ap.parse_args(argv)
    try:
        _run(args)
    except USER_ERRORS as e:  # bad input: one line naming it, exit status 2
        if args.debug:
            raise
        print(f"python -m ogul_hloc.detection.train: error: {error_line(e)}", file=sys.stderr)
        raise SystemExit(USER_ERROR_STATUS) from None


def night_from_args(args: argparse.Namespace) -> NightRendering | None:
    """The night options the flags ask for (on ``--resume``: None or the stored ones)."""
    # absent flags are None: the defaults, or on --resume the stored options (flags that
    # differ from those are refused); a state that stores none takes the flags, as before
    values = {f: getattr(args, flag[2:].replace("-", "_")) for f, flag in NIGHT_FLAGS.items()}
    given = {k: v for k, v in values.items() if v is not None}
    if args.resume is None:
        return NightRendering(**given)
    if not given:
        return None
    stored = stored_night(torch.load(args.resume, map_location="cpu", weights_only=False))
    if stored is None:  # an older state: the flags over the defaults, as before
        return NightRendering(**given)
    refuse_other_night(args.resume, given, stored)  # before the data are loaded
    return stored


def _run(args: argparse.Namespace) -> None:
    """Train and / or calibrate as ``args`` say (``main``'s parsed command line)."""
    flips = tuple(float(f) for f in args.flip_scales.split(",") if f.strip())
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    if classes != list(BOX_CLASSES[: len(classes)]):
        raise ValueError(f"--classes must be a prefix of {','.join(BOX_CLASSES)}")
    for flag, path in (("--data", args.data), ("--spb", args.spb), ("--init", args.init),
                       ("--resume", args.resume), ("--split", args.split),
                       ("--pseudo-teacher", args.pseudo_teacher),
                       ("--frozen-aliked", args.frozen_aliked)):  # fmt: skip
        if path is not None and not Path(path).exists():
            raise FileNotFoundError(f"{flag} {path}: no such file or folder")
    night = night_from_args(args) if not args.calibrate_only else None
    fresh = frozen_aliked(args)  # (checked before any data are loaded)
    if args.spb is not None or classes != ["window"] or args.resume is not None or fresh:
        _main_multi(args, classes, night, fresh)
        return
    if args.data is None:
        raise ValueError("--data (LabelMeFacade root) is required")
    split = load_split(args.split) if args.split else load_split()
    if not args.calibrate_only:
        names = split["train"][: args.max_images] if args.max_images else split["train"]
        samples = load_samples(args.data, names, max_side=640)
        train(
            samples, args.out, minutes=args.minutes, max_steps=args.steps, batch=args.batch,
            crop=args.crop, lr=args.lr, seed=args.seed, ckpt_minutes=args.ckpt_minutes,
            meta_extra={"n_train_images": len(names), "threads": args.threads}, init=args.init,
            night=night,
        )  # fmt: skip
    if not args.no_calibrate:
        out_json = args.out.with_suffix(".val.json")
        calibrate(args.out, args.data, split["val"], out_json, args.beta, flips)


def frozen_aliked(args: argparse.Namespace) -> dict:
    """``train``'s config and backbone weights for ``--frozen-aliked W`` (none without it)."""
    w = args.frozen_aliked
    if w is None:
        return {}
    if args.init is not None or args.resume is not None:
        raise ValueError("--frozen-aliked starts a fresh model: drop --init / --resume")
    name = Path(w).stem
    cfg = {"arch": "aliked-frozen", "model_name": name, "neck": 64}
    return {"config": cfg, "backbone_weights": Path(w)}


def deadline_epoch(hhmm: str | None) -> float | None:
    """Epoch seconds of the next HH:MM UTC (None passes through)."""
    if hhmm is None:
        return None
    import datetime as dt

    now = dt.datetime.now(dt.timezone.utc)
    h, m = (int(x) for x in hhmm.split(":"))
    t = now.replace(hour=h, minute=m, second=0, microsecond=0)
    if t <= now:
        t += dt.timedelta(days=1)
    return t.timestamp()


def _main_multi(
    args: argparse.Namespace,
    classes: list[str],
    night: NightRendering | None = None,
    fresh: dict | None = None,
) -> None:
    """Multi-class training on the scene split of LabelMeFacade and/or SPB (val for calibration);
    ``fresh``: ``train``'s config and backbone weights of a new architecture (``frozen_aliked``)."""
    from .datasets import load_class_samples
    from .scenes import load_scene_split

    split = load_scene_split()
    sets = [(args.data, "labelmefacade", "labelme"), (args.spb, "spb", "yolo")]
    sets = [(root, key, fmt) for root, key, fmt in sets if root is not None]
    if not sets:
        raise ValueError("give --data (LabelMeFacade) and/or --spb")
    if not args.calibrate_only:
        samples, sizes = [], []
        for root, key, fmt in sets:
            names = split[key]["train"][: args.max_images or None]
            samples += load_class_samples(root, names, fmt, 640, f"loading {key}")
            sizes.append(len(samples) - sum(sizes))
        share = args.lmf_share if sets[0][1] == "labelmefacade" else None
        sample_p = dataset_shares(sizes, share)
        train(
            samples, args.out, minutes=args.minutes, max_steps=args.steps, batch=args.batch,
            crop=args.crop, lr=args.lr, seed=args.seed, ckpt_minutes=args.ckpt_minutes,
            meta_extra={"n_train_images": len(samples), "threads": args.threads,
                        "train_sets": [key for _, key, _ in sets], "lmf_share": share},
            init=args.init, classes=classes, resume=args.resume, ckpt_steps=args.ckpt_steps,
            stop_step=args.stop_step,
            deadline=deadline_epoch(args.until), device=args.device, night=night,
            sample_p=sample_p, teacher=args.pseudo_teacher, pseudo_threshold=args.pseudo_threshold,
            **(fresh or {}),
        )  # fmt: skip
    if not args.no_calibrate:
        val = [(root, split[key]["val"], fmt) for root, key, fmt in sets]
        out_json = args.out.with_suffix(".val.json")
        calibrate_sets(args.out, val, out_json, args.beta, not args.one_threshold)


if __name__ == "__main__":
    main()
