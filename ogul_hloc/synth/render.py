"""Rasterizer (per-plane homography warps + analytic z-buffer), lighting and sensor model.

All radiometry is in linear units: irradiance 1.0 ~ 33 klx (so the sun is ~3, a street lamp at 5 m
~1e-3); radiance of a Lambertian surface is albedo * E / pi. Images are tonemapped at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import Building, Plane, box_shadow

NEAR = 0.05


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] to linear."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to sRGB-encoded (the tonemap / gamma)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _down(img: np.ndarray, wrap: bool) -> np.ndarray:
    if wrap:
        p = 4
        pad = [(p, p), (p, p)] + [(0, 0)] * (img.ndim - 2)
        big = np.pad(img, pad, mode="wrap")
        return cv2.pyrDown(big)[p // 2 : -p // 2, p // 2 : -p // 2]
    return cv2.pyrDown(img)


def build_mips(img: np.ndarray, wrap: bool, min_size: int = 8) -> list[np.ndarray]:
    """Gaussian pyramid (level l has texel pitch 2^l)."""
    out = [img]
    while min(out[-1].shape[:2]) >= 2 * min_size and len(out) < 7:
        out.append(_down(out[-1], wrap))
    return out


def build_id_mips(ids: np.ndarray, levels: int) -> list[np.ndarray]:
    """Nearest-neighbour pyramid of an id map."""
    out = [ids]
    for _ in range(levels - 1):
        out.append(np.ascontiguousarray(out[-1][::2, ::2]))
    return out


@dataclass
class Lighting:
    """Global light description (sun direction etc.)."""

    sun_dir: np.ndarray  # unit vector towards the sun
    sun_irr: float = 3.0
    sun_col: tuple = (1.0, 0.96, 0.88)
    sky_irr: float = 0.6
    sky_col: tuple = (0.75, 0.85, 1.0)
    ground_albedo: float = 0.18
    night_ambient: float = 2e-4
    night_col: tuple = (0.7, 0.75, 1.0)


def sky_radiance(dirs: np.ndarray, night: bool, light: Lighting) -> np.ndarray:
    """Sky radiance (N, 3) for world directions (N, 3)."""
    dirs = dirs.astype(np.float32, copy=False)
    e = np.sqrt(np.clip(dirs[:, 2], 0, 1))[:, None]
    if night:
        hor = np.array([4e-4, 2.6e-4, 1.6e-4], np.float32)  # orange skyglow over the city
        zen = np.array([2e-5, 2.5e-5, 5e-5], np.float32)
        return hor[None] + (zen - hor)[None] * e
    hor = np.array([1.05, 1.1, 1.15], np.float32)
    zen = np.array([0.25, 0.42, 0.85], np.float32)
    g = np.clip(dirs @ light.sun_dir.astype(np.float32), 0, 1)
    g2 = g * g
    g8 = (g2 * g2) ** 2
    glow = g8 * g8 * g8  # g^24
    return hor[None] + (zen - hor)[None] * e + 1.5 * glow[:, None]


def shade_map(
    plane: Plane,
    tpm_lo: float,
    light: Lighting,
    lamps: list[dict],
    buildings: list[Building],
    night: bool,
    modulation: np.ndarray | None = None,
) -> np.ndarray:
    """Low-resolution radiance factor E/pi (h, w, 3) over a plane (albedo applied later)."""
    w_m, h_m = plane.size
    nu, nv = max(2, int(np.ceil(w_m * tpm_lo))), max(2, int(np.ceil(h_m * tpm_lo)))
    su, sv = w_m / nu, h_m / nv
    u = (np.arange(nu) + 0.5) * su
    v = (np.arange(nv) + 0.5) * sv
    uu, vv = np.meshgrid(u, v)
    X = plane.point(uu.ravel(), vv.ravel())
    n = plane.normal
    sky_vf = 0.5 * (1 + n[2])  # fraction of the sky hemisphere seen by the surface
    if not night:
        cosi = max(0.0, float(n @ light.sun_dir))
        direct = np.zeros(len(X))
        if cosi > 0:
            lit = ~box_shadow(X + 0.02 * n, light.sun_dir, buildings)
            direct = light.sun_irr * cosi * lit
        amb = light.sky_irr * sky_vf
        bounce = (
            (1 - sky_vf) * light.ground_albedo * (light.sun_irr * light.sun_dir[2] + light.sky_irr)
        )
        E = (
            direct[:, None] * np.asarray(light.sun_col)[None]
            + amb * np.asarray(light.sky_col)[None]
            + bounce
        )
    else:
        E = np.tile(light.night_ambient * sky_vf * np.asarray(light.night_col)[None], (len(X), 1))
        for lamp in lamps:
            L = np.asarray(lamp["position"])
            d = L - X
            r2 = np.maximum((d**2).sum(1), 0.05)
            cos = np.clip((d @ n) / np.sqrt(r2), 0, 1)
            # lamp heads are shielded: emit downwards/sideways only (cosine lobe on -z)
            down = np.sqrt(np.clip(d[:, 2] / np.sqrt(r2), 0, 1))
            E = E + (lamp["intensity"] * cos * down / r2)[:, None] * np.asarray(lamp["colour"])
    out = (E / np.pi).reshape(nv, nu, 3).astype(np.float32)
    if modulation is not None:
        out *= cv2.resize(modulation, (nu, nv), interpolation=cv2.INTER_LINEAR)[..., None]
    return out


@dataclass
class PlaneTex:
    """Render-ready texture layers of one plane."""

    rgba: list[np.ndarray]  # mip pyramid, uint8 (albedo sRGB + interior pattern)
    winid: list[np.ndarray] | None  # mip pyramid int16 global window ids, or None
    shade_day: np.ndarray
    shade_night: np.ndarray
    tpm_lo: float


def _clip_near(Xc: np.ndarray) -> np.ndarray:
    """Clip a convex polygon (N, 3) in camera coordinates to z >= NEAR."""
    out = []
    n = len(Xc)
    for i in range(n):
        a, b = Xc[i], Xc[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


_LIN_LUT = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
_SRGB_LUT = (linear_to_srgb(np.arange(4097) / 4096.0) * 255 + 0.5).astype(np.uint8)


def render_view(
    planes: list[Plane],
    texs: list[PlaneTex],
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    night: bool,
    light: Lighting,
    win_table: dict,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render linear radiance (H, W, 3), z-depth (H, W) (inf = sky) and surface id (H, W).

    K is in hloc pixel convention (pixel centres at integers). win_table holds per-window arrays
    `interior` (N,), `emission` (N, 3) (zero for unlit windows) indexed by global window id.
    """
    depth = np.full((height, width), np.inf, np.float32)
    sid = np.full((height, width), -1, np.int32)
    Kinv = np.linalg.inv(K)
    cam_c = -R.T @ t
    normals = np.stack([p.normal for p in planes])
    origins = np.stack([p.origin for p in planes])
    centres = np.stack([p.origin + 0.5 * (p.size[0] * p.ex + p.size[1] * p.ey) for p in planes])
    front = np.einsum("ij,ij->i", normals, cam_c[None] - origins) > 1e-9
    order = np.argsort(np.linalg.norm(centres - cam_c, axis=1))
    jobs = []
    xs_all = np.arange(width, dtype=np.float32)
    ys_all = np.arange(height, dtype=np.float32)[:, None]
    # pass 1: analytic z-buffer, front to back, with bbox occlusion culling
    for i in order:
        if not front[i]:
            continue
        p = planes[i]
        Xc = p.corners() @ R.T + t
        if (Xc[:, 2] < NEAR).all():
            continue
        poly = _clip_near(Xc)
        if len(poly) < 3:
            continue
        pr = poly @ K.T
        xy = pr[:, :2] / pr[:, 2:3]
        x0 = max(0, int(np.floor(xy[:, 0].min())))
        x1 = min(width, int(np.ceil(xy[:, 0].max())) + 1)
        y0 = max(0, int(np.floor(xy[:, 1].min())))
        y1 = min(height, int(np.ceil(xy[:, 1].max())) + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        zb = depth[y0:y1, x0:x1]
        if zb.max() < poly[:, 2].min():  # fully hidden behind nearer surfaces
            continue
        O_c = R @ p.origin + t
        M = np.stack([R @ p.ex, R @ p.ey, O_c], 1)  # plane (u, v, 1) -> camera coordinates
        Hinv = np.linalg.inv(K @ M)  # image -> plane metres (homogeneous)
        # well-conditioned float32 evaluation: 1/z is affine in the pixel, and plane
        # coordinates follow from the 3D point z * K^-1 p (no large cancellations)
        n_c = R @ p.normal
        d_c = float(n_c @ O_c)  # plane: n_c . X = d_c (< 0 for a front-facing plane)
        a = (n_c @ Kinv / d_c).astype(np.float32)
        au = (M[:, 0] @ Kinv).astype(np.float32)
        av = (M[:, 1] @ Kinv).astype(np.float32)
        u0, v0 = np.float32(M[:, 0] @ O_c), np.float32(M[:, 1] @ O_c)
        xs, ys = xs_all[x0:x1], ys_all[y0:y1]
        z = 1.0 / (a[0] * xs + (a[1] * ys + a[2]))
        u = z * (au[0] * xs + (au[1] * ys + au[2])) - u0
        v = z * (av[0] * xs + (av[1] * ys + av[2])) - v0
        w_m, h_m = p.size
        win = (u >= 0) & (u < w_m) & (v >= 0) & (v < h_m) & (z > NEAR) & (z < zb)
        if not win.any():
            continue
        zb[win] = z[win]
        sid[y0:y1, x0:x1][win] = i
        jobs.append((i, (x0, y0, x1, y1), Hinv))
    # pass 2: texture only the winning pixels of each plane
    rgba = np.zeros((height, width, 4), np.uint8)
    shade = np.zeros((height, width, 3), np.float32)
    winid = np.full((height, width), -1, np.int32)
    for i, (x0, y0, x1, y1), Hinv in jobs:
        m = sid[y0:y1, x0:x1] == i
        if not m.any():
            continue
        p, tex = planes[i], texs[i]
        bw, bh = x1 - x0, y1 - y0
        T = np.array([[1.0, 0, x0], [0, 1, y0], [0, 0, 1]])
        yy, xx = np.nonzero(m)
        # per-pixel texel footprint -> mip level
        wh = Hinv[2, 0] * (xx + x0) + Hinv[2, 1] * (yy + y0) + Hinv[2, 2]
        detJ = abs(np.linalg.det(Hinv)) / np.abs(wh) ** 3
        foot = p.tpm * np.sqrt(detJ)
        nlev = len(tex.rgba)
        lev = np.clip(np.floor(np.log2(np.maximum(foot, 1e-6)) + 0.3), 0, nlev - 1).astype(int)
        border = cv2.BORDER_WRAP if p.wrap else cv2.BORDER_REPLICATE
        gy, gx = yy + y0, xx + x0
        for lv in np.unique(lev):
            sel = lev == lv
            sy, sx = yy[sel], xx[sel]
            # warp only the rows spanned by this level
            r0, r1 = int(sy.min()), int(sy.max()) + 1
            tl = p.tpm / 2**lv
            S = np.array([[tl, 0, -0.5], [0, tl, -0.5], [0, 0, 1]])
            Tl = np.array([[1.0, 0, x0], [0, 1, y0 + r0], [0, 0, 1]])
            Mw = S @ Hinv @ Tl
            rg = cv2.warpPerspective(
                tex.rgba[lv],
                Mw,
                (bw, r1 - r0),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=border,
            )
            rgba[gy[sel], gx[sel]] = rg[sy - r0, sx]
            if tex.winid is not None:
                wi = cv2.warpPerspective(
                    tex.winid[min(lv, len(tex.winid) - 1)],
                    Mw,
                    (bw, r1 - r0),
                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=-1,
                )
                winid[gy[sel], gx[sel]] = wi[sy - r0, sx]
        sh_src = tex.shade_night if night else tex.shade_day
        S = np.array(
            [
                [sh_src.shape[1] / p.size[0], 0, -0.5],
                [0, sh_src.shape[0] / p.size[1], -0.5],
                [0, 0, 1],
            ]
        )
        sh = cv2.warpPerspective(
            sh_src,
            S @ Hinv @ T,
            (bw, bh),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        shade[gy, gx] = sh[yy, xx]
    # lighting
    img = _LIN_LUT[rgba[..., :3]] * shade
    flat = img.reshape(-1, 3)
    sidf = sid.ravel()
    sky = np.nonzero(sidf < 0)[0]
    glass = np.nonzero(winid.ravel() >= 0)[0]

    # per-pixel world ray directions (unit), float32
    A = (R.T @ Kinv).astype(np.float32)
    dimg = (
        A[:, 0][None, None] * xs_all[None, :, None]
        + A[:, 1][None, None] * ys_all[:, :, None]
        + A[:, 2][None, None]
    )
    dimg /= np.sqrt((dimg**2).sum(-1, keepdims=True))
    dflat = dimg.reshape(-1, 3)

    def world_dirs(idx: np.ndarray) -> np.ndarray:
        return dflat[idx]

    if len(sky):
        flat[sky] = sky_radiance(world_dirs(sky), night, light)
    if len(glass):
        d = world_dirs(glass)
        nn = normals[sidf[glass]]
        dn = np.sum(d * nn, 1, keepdims=True)
        refl = d - 2 * dn * nn
        cos = np.clip(-dn[:, 0], 0, 1)
        F = (0.04 + 0.96 * (1 - cos) ** 5)[:, None]
        Ls = sky_radiance(refl, night, light)
        # low reflected elevations see the buildings across the street rather than sky
        occl = 0.25 + 0.75 * np.clip((refl[:, 2] - 0.1) / 0.4, 0, 1)
        Ls = Ls * occl[:, None]
        wid = winid.ravel()[glass]
        pat = (rgba[..., 3].ravel()[glass] / 255.0)[:, None]
        if night:
            inner = win_table["emission"][wid] * (0.4 + 0.6 * pat)
        else:
            inner = win_table["interior"][wid][:, None] * (0.5 + 0.5 * pat) * light.sky_irr / np.pi
        flat[glass] = (F * Ls + (1 - F) * inner).astype(np.float32)
    if night:
        em = np.array([p.emissive for p in planes] + [0.0])
        e = em[sidf]
        on = e > 0
        if on.any():
            flat[on] = e[on, None] * np.array([20.0, 18.0, 14.0], np.float32)
    return img, depth, sid


def sensor(
    radiance: np.ndarray, rng: np.random.Generator, night: bool, conf: dict
) -> tuple[np.ndarray, dict]:
    """Auto-exposure, optical blur, shot + read noise, sRGB tonemap -> uint8 (H, W, 3) RGB."""
    lum = radiance @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    pct = conf["night_exposure_percentile"] if night else conf["day_exposure_percentile"]
    target = conf["exposure_target"]
    ref = float(np.percentile(lum[::2, ::2], pct))
    # a real camera cannot expose/amplify without bound (max exposure time x max ISO gain)
    scale = min(
        target / max(ref, 1e-9),
        conf["nominal_scale"] * conf["max_exposure_factor"] * conf["max_gain"],
    )
    # exposure time takes up to 8x, the rest is analogue gain (noise)
    ratio = scale / conf["nominal_scale"]
    t_exp = float(np.clip(ratio, 1.0 / 64, conf["max_exposure_factor"]))
    gain = max(ratio / t_exp, 1.0)
    v = radiance * np.float32(scale)
    sigma = conf["blur_sigma"] + (conf["night_extra_blur"] if night else 0.0)
    if sigma > 0:
        v = cv2.GaussianBlur(v, (0, 0), sigma)
    full = conf["full_well"]
    # shot (Poisson ~ Gaussian) and read noise are independent: one draw with the summed variance
    var = np.maximum(v, 0) * (gain / full) + (conf["read_noise_e"] * gain / full) ** 2
    v = v + rng.standard_normal(v.shape, dtype=np.float32) * np.sqrt(var)
    out = _SRGB_LUT[np.clip(v * 4096 + 0.5, 0, 4096).astype(np.int32)]
    return out, {"scale": scale, "gain": gain, "exposure": t_exp}
