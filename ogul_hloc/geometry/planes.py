"""Plane segmentation over image columns and per-plane rectification (OGuL section 3.1.2)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import logger
from .lines import segment_midpoints
from .quads import boxes_to_quads
from .types import SceneGeometry
from .vanishing import segment_vp_residuals

__all__ = [
    "RectifiedPlane",
    "default_plane_conf",
    "segment_planes",
    "column_votes",
    "rectifying_homography",
    "rectify_planes",
    "rectification_residuals",
    "apply_homography",
]


def default_plane_conf() -> dict:
    """Default configuration of :func:`segment_planes` / :func:`rectify_planes`."""
    return {
        "softmax_temperature": 1.0,  # deg, softmax(-residual / T) over all VPs
        "vote_threshold": 1.0,  # a confident column majority exceeds this vote ...
        "ratio_threshold": 2.0,  # ... and is this many times the second best
        "min_columns_rel": 0.05,  # a plane needs this fraction of the image width
        "max_zoom": 3.0,  # rectified canvas: drop regions magnified more than this (linear)
        "min_w_rel": 0.05,  # ... or closer to the plane's vanishing line than this
        "min_vp_separation": 30.0,  # deg between the vertical and horizontal directions
        "max_aspect": 8.0,  # reject rectified planes more elongated than this
    }


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (..., 2) points by a 3x3 homography."""
    p = np.asarray(pts, np.float64)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[..., 2:3]
    return q[..., :2] / np.where(np.abs(w) > 1e-15, w, 1e-15)


def column_votes(
    geom: SceneGeometry, image_size: tuple[int, int], conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Votes (Kh, W) of horizontal segments per column and the horizontal VP indices (Kh,)."""
    cfg = {**default_plane_conf(), **(conf or {})}
    w = int(image_size[0])
    hor = geom.vps.horizontal
    votes = np.zeros((len(hor), w))
    lab = geom.vps.segment_labels
    if len(hor) == 0 or w == 0:
        return votes, hor
    sel = np.isin(lab, hor)
    if not np.any(sel):
        return votes, hor
    seg = geom.segments[sel]
    res = segment_vp_residuals(seg, geom.vps.vps)  # (n, K) all VPs
    logit = -res / cfg["softmax_temperature"]
    logit -= logit.max(1, keepdims=True)
    p = np.exp(logit)
    p /= p.sum(1, keepdims=True)
    own = lab[sel]
    conf_own = p[np.arange(len(seg)), own]
    row = np.searchsorted(hor, own)
    x0 = np.clip(np.floor(np.minimum(seg[:, 0], seg[:, 2])).astype(int), 0, w - 1)
    x1 = np.clip(np.ceil(np.maximum(seg[:, 0], seg[:, 2])).astype(int), 0, w - 1)
    diff = np.zeros((len(hor), w + 1))
    np.add.at(diff, (row, x0), conf_own)
    np.add.at(diff, (row, x1 + 1), -conf_own)
    votes = np.cumsum(diff[:, :w], axis=1)
    return votes, hor


def _ml_split(vl: np.ndarray, vr: np.ndarray, alpha: float = 0.5) -> int:
    """Split index t maximising sum_{c<t} log p_left + sum_{c>=t} log p_right."""
    pl = (vl + alpha) / (vl + vr + 2 * alpha)
    ll, lr = np.log(pl), np.log(1 - pl)
    # score(t) = cumsum(ll)[t] + (sum(lr) - cumsum(lr)[t]), t = 0..n
    cl = np.r_[0.0, np.cumsum(ll)]
    cr = np.r_[0.0, np.cumsum(lr)]
    score = cl + (cr[-1] - cr)
    best = np.flatnonzero(score >= score.max() - 1e-9)
    return int(best[len(best) // 2])


def segment_planes(
    geom: SceneGeometry, image_size: tuple[int, int] | None = None, conf: dict | None = None
) -> np.ndarray:
    """Label each image column with a horizontal VP index (-1: none); (W,) int."""
    cfg = {**default_plane_conf(), **(conf or {})}
    size = image_size or geom.image_size
    w = int(size[0])
    labels = np.full(w, -1, np.int64)
    votes, hor = column_votes(geom, size, cfg)
    if len(hor) == 0 or not np.any(votes > 0):
        logger.debug("segment_planes: no horizontal votes, all columns unlabelled")
        return labels
    order = np.sort(votes, axis=0)[::-1]
    first = order[0]
    second = order[1] if len(hor) > 1 else np.zeros(w)
    confident = (first > cfg["vote_threshold"]) & (first > cfg["ratio_threshold"] * second)
    best = np.argmax(votes, axis=0)
    labels[confident] = hor[best[confident]]
    if not np.any(confident):
        return labels
    # fill unlabelled runs: between equal labels -> that label; between different labels ->
    # maximum-likelihood split; at the borders -> the single neighbouring label
    lab_idx = np.flatnonzero(labels >= 0)
    out = labels.copy()
    out[: lab_idx[0]] = labels[lab_idx[0]]
    out[lab_idx[-1] + 1 :] = labels[lab_idx[-1]]
    gaps = np.flatnonzero(np.diff(lab_idx) > 1)
    row_of = {int(h): i for i, h in enumerate(hor)}
    for g in gaps:
        a, b = lab_idx[g], lab_idx[g + 1]  # labelled columns bounding the gap (a+1 .. b-1)
        left, right = labels[a], labels[b]
        if left == right:
            out[a + 1 : b] = left
            continue
        vl, vr = votes[row_of[int(left)], a + 1 : b], votes[row_of[int(right)], a + 1 : b]
        t = _ml_split(vl, vr)
        out[a + 1 : a + 1 + t] = left
        out[a + 1 + t : b] = right
    return out


def rectifying_homography(
    v_vert: np.ndarray, v_hor: np.ndarray, centre: np.ndarray
) -> np.ndarray | None:
    """Projective part sending v_hor to x-infinity and v_vert to y-infinity, upright at centre."""
    p0 = np.array([centre[0], centre[1], 1.0])
    r1 = np.cross(v_vert, p0)  # lines through the vertical VP become x = const
    r2 = np.cross(v_hor, p0)  # lines through the horizontal VP become y = const
    r3 = np.cross(v_vert, v_hor)  # the plane's vanishing line goes to infinity
    for r in (r1, r2, r3):
        n = np.linalg.norm(r)
        if not np.isfinite(n) or n < 1e-12:
            return None
        r /= n
    if r3 @ p0 < 0:
        r3 = -r3
    # keep the orientation: +x right and +y down around the centre
    if r1 @ (p0 + [1.0, 0, 0]) < 0:
        r1 = -r1
    if r2 @ (p0 + [0, 1.0, 0]) < 0:
        r2 = -r2
    H = np.stack([r1, r2, r3])
    if abs(np.linalg.det(H)) < 1e-12:
        return None
    s = r3 @ p0
    return H / s  # w = 1 at the centre


@dataclass
class RectifiedPlane:
    """One rectified facade plane."""

    image: np.ndarray  # rectified image (masked to the plane's columns)
    H: np.ndarray  # 3x3 rectified-from-original
    vp_ids: tuple[int, int]  # (vertical, horizontal) VP indices
    columns: tuple[int, int]  # first and last original column of the plane
    mask: np.ndarray | None = None  # (h, w) bool, rectified pixels inside the plane region
    column_mask: np.ndarray | None = None  # (W,) bool, original columns of the plane

    @property
    def H_inv(self) -> np.ndarray:
        """Original-from-rectified homography."""
        return np.linalg.inv(self.H)

    def boxes_to_original(self, boxes_xyxy: np.ndarray) -> np.ndarray:
        """Map (M, 4) boxes in the rectified image to (M, 4, 2) float32 quads in the original."""
        q = boxes_to_quads(boxes_xyxy).astype(np.float64)
        return apply_homography(self.H_inv, q).astype(np.float32)

    def points_to_rectified(self, pts: np.ndarray) -> np.ndarray:
        """Map (..., 2) original points into the rectified image."""
        return apply_homography(self.H, pts)


def _affine_fit(u: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """Least-squares (scale, shift) with x ~ scale * u + shift; scale forced positive."""
    a = np.c_[u, np.ones_like(u)]
    (s, t), *_ = np.linalg.lstsq(a, x, rcond=None)
    if not np.isfinite(s) or s <= 1e-6:
        s = max(np.std(x) / max(np.std(u), 1e-12), 1e-6)
        t = np.mean(x) - s * np.mean(u)
    return float(s), float(t)


def rectify_planes(
    image: np.ndarray, geom: SceneGeometry, max_size: int = 2048, conf: dict | None = None
) -> list[RectifiedPlane]:
    """Rectify each facade plane (vertical VP + one horizontal VP) to a bounded canvas."""
    cfg = {**default_plane_conf(), **(conf or {})}
    img = np.asarray(image)
    w_img, h_img = geom.image_size
    vert = geom.vertical_vp
    if vert < 0 or len(geom.vps.horizontal) == 0:
        logger.debug("rectify_planes: no vertical/horizontal VP pair, no plane rectified")
        return []
    cols = geom.columns if geom.columns is not None else segment_planes(geom, geom.image_size)
    planes = []
    hor = geom.vps.horizontal
    for h in hor:
        if len(hor) == 1 and not np.any(cols == h):
            in_plane = np.ones(w_img, bool)  # single facade without confident columns
        else:
            in_plane = _drop_short_runs(cols == h, max(2, cfg["min_columns_rel"] * w_img))
            if not in_plane.any():
                continue
        plane = _rectify_one(img, geom, vert, int(h), in_plane, max_size, cfg)
        if plane is not None:
            planes.append(plane)
    if not planes:
        logger.debug("rectify_planes: no plane could be rectified")
    return planes


def _drop_short_runs(mask: np.ndarray, min_len: float) -> np.ndarray:
    """Keep only the runs of True in a 1-D mask that are at least min_len long."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    keep = np.zeros(len(mask) + 1, np.int64)
    long = (ends - starts) >= min_len
    np.add.at(keep, starts[long], 1)
    np.add.at(keep, ends[long], -1)
    return np.cumsum(keep)[:-1] > 0


def _rectify_one(
    img: np.ndarray,
    geom: SceneGeometry,
    vert: int,
    h: int,
    cols: np.ndarray,
    max_size: int,
    cfg: dict,
) -> RectifiedPlane | None:
    w_img, h_img = geom.image_size
    where = np.flatnonzero(cols)
    c0, c1 = int(where[0]), int(where[-1])
    vv, vh = geom.vps.vps[vert], geom.vps.vps[h]
    centre = np.array([float(np.median(where)), (h_img - 1) / 2.0])
    # the two vanishing directions seen from the plane centre must not be (anti)parallel
    dv, dh = vv[:2] - vv[2] * centre, vh[:2] - vh[2] * centre
    cosang = abs(dv @ dh) / max(np.linalg.norm(dv) * np.linalg.norm(dh), 1e-300)
    if np.degrees(np.arccos(min(1.0, cosang))) < cfg["min_vp_separation"]:
        logger.debug("rectify_planes: VPs %d and %d too close in direction, plane skipped", vert, h)
        return None
    Hp = rectifying_homography(vv, vh, centre)
    if Hp is None:
        logger.debug("rectify_planes: degenerate VPs for plane %d", h)
        return None
    # region: the plane's column strip, on the image side of its vanishing line
    gcols = where[np.unique(np.linspace(0, len(where) - 1, 33).round().astype(int))]
    gx, gy = np.meshgrid(gcols.astype(np.float64), np.linspace(0, h_img - 1, 33))
    grid = np.c_[gx.ravel(), gy.ravel()]
    wv = grid @ Hp[2, :2] + Hp[2, 2]  # w = 1 at the centre
    # points of this plane's inlier segments (for the affine fit)
    lab = geom.vps.segment_labels
    seg = geom.segments[(lab == vert) | (lab == h)]
    mid = segment_midpoints(seg) if len(seg) else np.zeros((0, 2))
    in_cols = (
        cols[np.clip(np.round(mid[:, 0]).astype(int), 0, w_img - 1)]
        if len(seg)
        else np.zeros(0, bool)
    )
    pts = np.r_[seg[in_cols, 0:2], seg[in_cols, 2:4]] if len(seg) else np.zeros((0, 2))
    pw = pts @ Hp[2, :2] + Hp[2, 2] if len(pts) else np.zeros(0)
    pts = pts[pw > cfg["min_w_rel"]]
    if len(pts) < 4:
        pts = grid[wv > cfg["min_w_rel"]]
    if len(pts) < 4:
        logger.debug("rectify_planes: plane %d lies beyond its vanishing line", h)
        return None
    u = apply_homography(Hp, pts)
    sx, tx = _affine_fit(u[:, 0], pts[:, 0])
    sy, ty = _affine_fit(u[:, 1], pts[:, 1])
    H = np.array([[sx, 0, tx], [0, sy, ty], [0, 0, 1.0]]) @ Hp
    # bounded canvas: keep grid points with a sane magnification
    det = np.linalg.det(H) / np.where(np.abs(wv) > 1e-12, wv, 1e-12) ** 3
    keep = (wv > cfg["min_w_rel"]) & (det > 0) & (det <= cfg["max_zoom"] ** 2)
    if keep.sum() < 4:
        logger.debug("rectify_planes: plane %d too distorted to rectify", h)
        return None
    r = apply_homography(H, grid[keep])
    lo, hi = r.min(0), r.max(0)
    size = hi - lo
    s = min(1.0, max_size / max(size.max(), 1e-9))
    T = np.array([[s, 0, -s * lo[0]], [0, s, -s * lo[1]], [0, 0, 1.0]])
    H = T @ H
    out_w, out_h = int(np.ceil(size[0] * s)) + 1, int(np.ceil(size[1] * s)) + 1
    if out_w < 8 or out_h < 8 or max(out_w, out_h) > cfg["max_aspect"] * min(out_w, out_h):
        logger.debug("rectify_planes: plane %d rectified to a degenerate %dx%d", h, out_w, out_h)
        return None
    H = H / H[2, 2]
    rect = cv2.warpPerspective(img, H, (out_w, out_h), flags=cv2.INTER_LINEAR)
    # mask: rectified pixels whose source lies in the plane's columns and the valid side
    yy, xx = np.mgrid[0:out_h, 0:out_w]
    src = apply_homography(np.linalg.inv(H), np.stack([xx, yy], -1).astype(np.float64))
    ws = src @ Hp[2, :2] + Hp[2, 2]
    mask = (
        cols[np.clip(np.round(src[..., 0]).astype(int), 0, w_img - 1)]
        & (src[..., 0] >= -0.5)
        & (src[..., 0] <= w_img - 0.5)
        & (src[..., 1] >= -0.5)
        & (src[..., 1] <= h_img - 0.5)
        & (ws > cfg["min_w_rel"])
    )
    rect = np.where(mask[..., None] if rect.ndim == 3 else mask, rect, 0).astype(img.dtype)
    return RectifiedPlane(
        image=rect, H=H, vp_ids=(vert, h), columns=(c0, c1), mask=mask, column_mask=cols.copy()
    )


def rectification_residuals(plane: RectifiedPlane, geom: SceneGeometry) -> np.ndarray:
    """Angles (deg) of the plane's VP inlier segments to the rectified horizontal/vertical."""
    vert, h = plane.vp_ids
    lab = geom.vps.segment_labels
    c0, c1 = plane.columns
    colmask = plane.column_mask
    mid = segment_midpoints(geom.segments) if len(geom.segments) else np.zeros((0, 2))
    if colmask is not None and len(mid):
        in_cols = colmask[np.clip(np.round(mid[:, 0]).astype(int), 0, len(colmask) - 1)]
    else:
        in_cols = (mid[:, 0] >= c0) & (mid[:, 0] <= c1)
    out = []
    for k, axis in ((vert, 1), (h, 0)):
        s = geom.segments[(lab == k) & in_cols]
        if not len(s):
            continue
        a, b = plane.points_to_rectified(s[:, 0:2]), plane.points_to_rectified(s[:, 2:4])
        ok = (
            plane.mask[
                np.clip(np.round(a[:, 1]).astype(int), 0, plane.mask.shape[0] - 1),
                np.clip(np.round(a[:, 0]).astype(int), 0, plane.mask.shape[1] - 1),
            ]
            if plane.mask is not None
            else np.ones(len(s), bool)
        )
        d = (b - a)[ok]
        ang = np.degrees(np.arctan2(np.abs(d[:, 1 - axis]), np.abs(d[:, axis])))
        out.append(ang)
    return np.concatenate(out) if out else np.zeros(0)
