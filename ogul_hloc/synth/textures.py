"""Procedural textures (albedo in sRGB uint8) for the synthetic city: facades, ground, poles."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

PALETTES = {
    "brick": [(150, 70, 50), (125, 55, 40), (170, 110, 70), (140, 90, 75), (110, 60, 50)],
    "plaster": [
        (225, 210, 180),
        (200, 190, 170),
        (215, 180, 150),
        (190, 200, 195),
        (230, 225, 215),
        (200, 160, 130),
        (170, 175, 185),
    ],
    "stone": [(185, 175, 160), (160, 155, 150), (200, 190, 170)],
}
FRAME_COLOURS = [(235, 235, 230), (70, 50, 35), (40, 60, 45), (90, 90, 95), (200, 190, 170)]
DOOR_COLOURS = [(90, 55, 30), (60, 40, 25), (40, 55, 70), (110, 30, 30), (50, 50, 50)]


def value_noise(
    shape: tuple[int, int], rng: np.random.Generator, cell: float, octaves: int = 4
) -> np.ndarray:
    """Multi-octave value noise in [-1, 1] (approximately), float32, `cell` in texels."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    amp, total = np.float32(1.0), 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(np.ceil(h / cell)) + 2), max(2, int(np.ceil(w / cell)) + 2)
        grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
        out += amp * up[:h, :w]
        total += amp
        amp *= np.float32(0.5)
        cell = max(1.0, cell / 2)
    return out / np.float32(total)


def periodic_noise(
    n: int, rng: np.random.Generator, beta: float = 1.6, fmin: float = 2.0
) -> np.ndarray:
    """Seamless (periodic) 1/f^beta noise on an n x n tile, unit std, float32."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n) * n
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    spec = np.where(fr >= fmin, 1.0 / np.maximum(fr, 1e-6) ** (beta / 2), 0.0)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * spec))
    return (out / (out.std() + 1e-9)).astype(np.float32)


def _joint_weight(pos: np.ndarray, period: float, joint: float, tpm: float) -> np.ndarray:
    """Anti-aliased coverage (0..1) of joints of width `joint` repeating every `period` metres."""
    fr = np.mod(pos, period)
    d = np.minimum(fr, period - fr)
    return np.clip(0.5 + (joint / 2 - d) * tpm, 0.0, 1.0)


@dataclass
class WindowSpec:
    """A window on a facade, in facade metres (u right, v down from the top edge)."""

    u0: float
    v0: float
    u1: float
    v1: float
    frame: float
    kind: str = "window"  # 'window' | 'shop'
    meta: dict = field(default_factory=dict)


def _grid(h: int, w: int, tpm: float) -> tuple[np.ndarray, np.ndarray]:
    um = ((np.arange(w) + 0.5) / tpm).astype(np.float32)[None, :]
    vm = ((np.arange(h) + 0.5) / tpm).astype(np.float32)[:, None]
    return um, vm


def _rect_slices(
    u0: float, v0: float, u1: float, v1: float, tpm: float, h: int, w: int
) -> tuple[slice, slice]:
    """Texel slices covering a metric rectangle (texel centres inside)."""
    c0 = int(np.clip(np.ceil(u0 * tpm - 0.5), 0, w))
    c1 = int(np.clip(np.ceil(u1 * tpm - 0.5), 0, w))
    r0 = int(np.clip(np.ceil(v0 * tpm - 0.5), 0, h))
    r1 = int(np.clip(np.ceil(v1 * tpm - 0.5), 0, h))
    return slice(r0, r1), slice(c0, c1)


def _bond(
    um: np.ndarray,
    vm: np.ndarray,
    course: float,
    length: float,
    joint: float,
    shift_odd: float,
    tpm: float,
    rng: np.random.Generator,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Running-bond masonry: per-unit colour offsets (h, w) and joint coverage (h, w)."""
    row = np.floor(vm[:, 0] / course).astype(np.int64)  # (h,)
    odd = (row % 2).astype(bool)
    u = um[0]
    col_e = np.floor(u / length).astype(np.int64)
    col_o = np.floor((u + shift_odd) / length).astype(np.int64)
    ju_e = _joint_weight(u, length, joint, tpm)
    ju_o = _joint_weight(u + shift_odd, length, joint, tpm)
    jv = _joint_weight(vm[:, 0], course, joint, tpm)
    table = rng.normal(0, sigma, (int(row.max()) + 2, int(col_o.max()) + 2)).astype(np.float32)
    cols = np.where(odd[:, None], col_o[None], col_e[None])
    per = table[row[:, None], cols]
    ju = np.where(odd[:, None], ju_o[None], ju_e[None])
    return per, np.maximum(ju, jv[:, None])


def wall_albedo(
    material: str,
    colour: tuple[int, int, int],
    h: int,
    w: int,
    tpm: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Wall albedo (float32 0..1 sRGB-encoded) for brick / plaster / stone."""
    um, vm = _grid(h, w, tpm)
    base = np.asarray(colour, np.float32) / 255.0
    blotch = value_noise((h, w), rng, cell=1.5 * tpm, octaves=3)
    fine = value_noise((h, w), rng, cell=max(2.0, 0.08 * tpm), octaves=2)
    if material == "brick":
        per, mort = _bond(um, vm, 0.075, 0.225, 0.012, 0.1125, tpm, rng, 0.08)
        lum = 1 + per + 0.10 * fine
        mcol = np.array([0.72, 0.70, 0.66], np.float32)
        alb = (base * (1 - mort[..., None])) * lum[..., None] + mcol * mort[..., None]
    elif material == "stone":
        per, jw = _bond(um, vm, 0.45, 0.9, 0.015, 0.37, tpm, rng, 0.05)
        lum = (1 + per + 0.08 * fine) * (1 - 0.45 * jw)
        alb = base * lum[..., None]
    else:
        lum = 1 + 0.12 * fine + 0.02 * rng.standard_normal((h, w), dtype=np.float32)
        alb = base * lum[..., None]
    # large-scale blotches and dirt streaks darkening towards the bottom
    streak = value_noise((1, w), rng, cell=0.7 * tpm, octaves=2)
    shade = (1 + 0.12 * blotch) * (1 - 0.06 * (vm / max(float(vm.max()), 1e-6)) * (1 + streak))
    alb *= shade[..., None]
    return np.clip(alb, 0, 1, out=alb)


def _glass_pattern(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Interior pattern (0..1) seen through a window: curtains, blinds, half-curtain, plain."""
    kind = rng.integers(0, 4)
    y = np.linspace(0, 1, max(h, 1), dtype=np.float32)[:, None]
    x = np.linspace(0, 1, max(w, 1), dtype=np.float32)[None, :]
    if kind == 0:  # curtain folds
        p = 0.65 + 0.35 * np.sin(2 * np.pi * x * rng.uniform(4, 9) + rng.uniform(0, 6))
        p = p * np.ones_like(y)
    elif kind == 1:  # blinds
        p = 0.6 + 0.4 * (np.sin(2 * np.pi * y * rng.uniform(10, 20)) > 0)
        p = p * np.ones_like(x)
    elif kind == 2:  # half curtain
        p = np.where(x < rng.uniform(0.3, 0.7), 0.9, 0.5) * np.ones_like(y)
    else:  # plain interior with a soft vertical gradient
        p = (0.7 + 0.3 * y) * np.ones_like(x)
    return np.clip(p, 0, 1).astype(np.float32)


def facade_texture(
    width_m: float,
    height_m: float,
    tpm: float,
    rng: np.random.Generator,
    storeys: list[float],
    material: str,
    colour: tuple[int, int, int],
    with_ground_floor: bool = True,
    window_density: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, list[WindowSpec]]:
    """Facade albedo/pattern/window-id textures and its window list.

    Returns (rgba uint8 (H,W,4): sRGB albedo + interior pattern, winid int16 (H,W) local window
    index or -1, windows list[WindowSpec]).
    """
    h, w = int(np.ceil(height_m * tpm)), int(np.ceil(width_m * tpm))
    alb = wall_albedo(material, colour, h, w, tpm, rng)
    pattern = np.zeros((h, w), np.float32)
    winid = np.full((h, w), -1, np.int16)
    windows: list[WindowSpec] = []
    frame_col = np.asarray(FRAME_COLOURS[rng.integers(len(FRAME_COLOURS))], np.float32) / 255
    sill_col = np.asarray((205, 200, 190), np.float32) / 255 * rng.uniform(0.85, 1.05)
    # storey lines measured from the ground; v is from the top
    levels = np.cumsum([0.0] + list(storeys))  # heights of floor lines above ground
    top = height_m

    def v_of(z: float) -> float:
        return top - z

    # cornices between storeys
    for z in levels[1:-1] if len(levels) > 2 else []:
        if rng.random() < 0.6:
            rs, cs = _rect_slices(0, v_of(z) - 0.12, width_m, v_of(z), tpm, h, w)
            alb[rs, cs] = sill_col * 0.95
            rs2, _ = _rect_slices(0, v_of(z), width_m, v_of(z) + 0.05, tpm, h, w)
            alb[rs2, cs] *= 0.6  # shadow line below cornice
    spacing = rng.uniform(2.0, 3.4) / max(window_density, 1e-3)
    ww, wh = rng.uniform(0.9, 1.4), rng.uniform(1.3, 1.8)
    ww = min(ww, spacing - 0.5)
    ncol = max(1, int((width_m - 1.0) // spacing))
    margin = (width_m - ncol * spacing) / 2
    frame_t = rng.uniform(0.06, 0.1)
    muntin = rng.random() < 0.6

    def draw_window(
        u0: float,
        v0: float,
        u1: float,
        v1: float,
        kind: str,
        sill: bool = True,
        mullions: bool = muntin,
    ) -> None:
        wid = len(windows)
        windows.append(WindowSpec(u0, v0, u1, v1, frame_t, kind))
        rs, cs = _rect_slices(u0, v0, u1, v1, tpm, h, w)
        alb[rs, cs] = frame_col
        gi = _rect_slices(u0 + frame_t, v0 + frame_t, u1 - frame_t, v1 - frame_t, tpm, h, w)
        gh, gw = gi[0].stop - gi[0].start, gi[1].stop - gi[1].start
        if gh <= 0 or gw <= 0:
            return
        winid[gi] = wid
        pattern[gi] = _glass_pattern(gh, gw, rng)
        if mullions:
            uc = (u0 + u1) / 2
            rs3, cs3 = _rect_slices(uc - frame_t / 3, v0, uc + frame_t / 3, v1, tpm, h, w)
            winid[rs3, cs3] = -1
            alb[rs3, cs3] = frame_col
            vc = v0 + (v1 - v0) * 0.33
            rs4, cs4 = _rect_slices(u0, vc - frame_t / 3, u1, vc + frame_t / 3, tpm, h, w)
            winid[rs4, cs4] = -1
            alb[rs4, cs4] = frame_col
        # reveal shadow at the top/left inside the frame (baked occlusion)
        rs5, cs5 = _rect_slices(u0 - 0.04, v0 - 0.04, u1 + 0.04, v0, tpm, h, w)
        alb[rs5, cs5] *= 0.7
        if sill:
            rs6, cs6 = _rect_slices(u0 - 0.07, v1, u1 + 0.07, v1 + 0.08, tpm, h, w)
            alb[rs6, cs6] = sill_col
            rs7, cs7 = _rect_slices(u0 - 0.07, v1 + 0.08, u1 + 0.07, v1 + 0.13, tpm, h, w)
            alb[rs7, cs7] *= 0.55

    first = 1 if with_ground_floor else 0
    for si in range(first, len(storeys)):
        z0 = levels[si]
        zb = z0 + rng.uniform(0.8, 1.0)
        zt = min(zb + wh, levels[si + 1] - 0.35)
        if zt - zb < 0.6:
            continue
        for c in range(ncol):
            if rng.random() > 0.93:  # occasional missing window
                continue
            uc = margin + (c + 0.5) * spacing
            draw_window(uc - ww / 2, v_of(zt), uc + ww / 2, v_of(zb), "window")
    if with_ground_floor and len(storeys) > 0:
        gf = storeys[0]
        base = rng.random() < 0.5
        if base:  # stone plinth
            rs, cs = _rect_slices(0, v_of(0.6), width_m, height_m, tpm, h, w)
            alb[rs, cs] = alb[rs, cs] * 0.6 + 0.4 * sill_col * 0.8
        ndoor = 1 if width_m < 14 else 2
        door_cols = sorted(rng.choice(ncol, size=min(ndoor, ncol), replace=False).tolist())
        door_col = np.asarray(DOOR_COLOURS[rng.integers(len(DOOR_COLOURS))], np.float32) / 255
        shop = rng.random() < 0.5
        for c in range(ncol):
            uc = margin + (c + 0.5) * spacing
            if c in door_cols:
                dw, dh = rng.uniform(1.0, 1.5), min(rng.uniform(2.2, 2.6), gf - 0.4)
                rs, cs = _rect_slices(
                    uc - dw / 2 - 0.08, v_of(dh + 0.08), uc + dw / 2 + 0.08, height_m, tpm, h, w
                )
                alb[rs, cs] = frame_col * 0.9
                rs, cs = _rect_slices(uc - dw / 2, v_of(dh), uc + dw / 2, height_m, tpm, h, w)
                alb[rs, cs] = door_col
                for k in range(2):  # panels
                    p0 = v_of(dh) + 0.15 + k * (dh - 0.3) / 2
                    rs, cs = _rect_slices(
                        uc - dw / 2 + 0.12, p0, uc + dw / 2 - 0.12, p0 + (dh - 0.45) / 2, tpm, h, w
                    )
                    alb[rs, cs] = door_col * 0.75
                continue
            if shop:
                sw = min(spacing - 0.4, rng.uniform(1.8, 3.0))
                draw_window(
                    uc - sw / 2,
                    v_of(min(gf - 0.5, 3.0)),
                    uc + sw / 2,
                    v_of(0.55),
                    "shop",
                    sill=False,
                    mullions=False,
                )
            else:
                zb = rng.uniform(0.9, 1.1)
                zt = min(zb + wh, gf - 0.4)
                if zt - zb > 0.6:
                    draw_window(uc - ww / 2, v_of(zt), uc + ww / 2, v_of(zb), "window")
    # parapet line at the top
    rs, cs = _rect_slices(0, 0, width_m, 0.25, tpm, h, w)
    alb[rs, cs] = alb[rs, cs] * 0.5 + 0.5 * sill_col
    rgba = np.concatenate([alb, pattern[..., None]], -1)
    return (np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8), winid, windows


def ground_tile(n: int, tpm: float, rng: np.random.Generator) -> np.ndarray:
    """Seamless asphalt / paving tile (n x n texels), rgba uint8 (pattern channel 0)."""
    noise = periodic_noise(n, rng, beta=1.2, fmin=2.0)
    grit = rng.standard_normal((n, n)).astype(np.float32)
    grit = cv2.GaussianBlur(np.pad(grit, 4, mode="wrap"), (0, 0), 0.7)[4:-4, 4:-4]
    grit /= grit.std() + 1e-9
    base = np.array([0.33, 0.33, 0.34], np.float32)
    alb = base * (1 + 0.10 * noise[..., None] + 0.10 * grit[..., None])
    # sparse cracks / patches
    patches = periodic_noise(n, rng, beta=2.5, fmin=1.0)
    alb *= (1 - 0.12 * (patches > 1.2))[..., None]
    rgba = np.concatenate([np.clip(alb, 0, 1), np.zeros((n, n, 1), np.float32)], -1)
    return (rgba * 255 + 0.5).astype(np.uint8)


def metal_texture(
    h: int, w: int, rng: np.random.Generator, colour: tuple[int, int, int] = (60, 65, 60)
) -> np.ndarray:
    """Painted metal (poles, lamp heads), rgba uint8."""
    n = value_noise((h, w), rng, cell=8, octaves=3)
    alb = np.asarray(colour, np.float32)[None, None] / 255 * (1 + 0.15 * n[..., None])
    rgba = np.concatenate([np.clip(alb, 0, 1), np.zeros((h, w, 1), np.float32)], -1)
    return (rgba * 255 + 0.5).astype(np.uint8)
