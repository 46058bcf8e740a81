"""Vanishing points by sequential RANSAC on line segments (OGuL section 3.1)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import logger
from .lines import segment_lengths, segment_midpoints

__all__ = [
    "VanishingPoints",
    "default_vp_conf",
    "estimate_vanishing_points",
    "segment_vp_residuals",
    "normalize_homogeneous",
]

VERTICAL, HORIZONTAL = 0, 1


def default_vp_conf() -> dict:
    """Default configuration of :func:`estimate_vanishing_points`."""
    return {
        "seed": 0,
        "num_hypotheses": 800,  # two-segment samples per RANSAC round
        "inlier_angle": 1.5,  # deg, segment vs. midpoint->VP line
        "min_inliers": 6,  # stop when the best VP has fewer inliers
        "min_inlier_ratio": 0.02,  # ... or fewer than this fraction of all segments
        "max_vps": 6,
        "refine_iters": 3,
        "refine_length_power": 0.0,  # refinement weight = confidence * length ** (1 + this)
        "merge_angle": 2.0,  # deg between VP directions (normalised camera) to merge
        "vertical_max_angle": 40.0,  # deg, median inlier tilt from the image vertical
        "horizontal_min_angle": 45.0,  # deg, median inlier tilt from the image vertical
        "orthogonality_tol": 12.0,  # deg, with K: |angle(vertical, horizontal) - 90|
    }


@dataclass
class VanishingPoints:
    """Vanishing points of one image (pixel homogeneous, unit norm)."""

    vps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3) float64
    kinds: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int8))  # 0 vert, 1 hor
    segment_labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    num_inliers: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))

    def __len__(self) -> int:
        return len(self.vps)

    @property
    def vertical(self) -> np.ndarray:
        """Indices of vertical VPs."""
        return np.flatnonzero(self.kinds == VERTICAL)

    @property
    def horizontal(self) -> np.ndarray:
        """Indices of horizontal VPs."""
        return np.flatnonzero(self.kinds == HORIZONTAL)


def normalize_homogeneous(v: np.ndarray) -> np.ndarray:
    """Unit-norm homogeneous vectors with a deterministic sign (w >= 0, else first coord > 0)."""
    v = np.atleast_2d(np.asarray(v, np.float64))
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    v = v / np.where(n > 0, n, 1.0)
    w = v[:, 2]
    ref = np.where(np.abs(w) > 1e-12, w, np.where(np.abs(v[:, 0]) > 1e-12, v[:, 0], v[:, 1]))
    return v * np.where(ref < 0, -1.0, 1.0)[:, None]


def _similarity(image_size: tuple[int, int]) -> np.ndarray:
    """Pixel -> normalised coordinates (centre at 0, long side ~ 2), a similarity."""
    w, h = image_size
    s = max(w, h) / 2.0
    return np.array([[1 / s, 0, -(w - 1) / 2 / s], [0, 1 / s, -(h - 1) / 2 / s], [0, 0, 1]])


def _sin_residuals(
    mid: np.ndarray, udir: np.ndarray, vps: np.ndarray, eps: float = 1e-9
) -> np.ndarray:
    """|sin| of the angle between each segment and the line midpoint->VP; (H, N)."""
    # direction midpoint -> VP for homogeneous VP (x, y, w): (x - w*mx, y - w*my)
    dx = vps[:, None, 0] - vps[:, None, 2] * mid[None, :, 0]
    dy = vps[:, None, 1] - vps[:, None, 2] * mid[None, :, 1]
    nd = np.sqrt(dx * dx + dy * dy)
    cr = np.abs(udir[None, :, 0] * dy - udir[None, :, 1] * dx)
    return np.where(nd > eps, cr / np.maximum(nd, eps), 1.0)


def _inlier_mask(hyp: np.ndarray, lines: np.ndarray, mid: np.ndarray, sin_thr: float) -> np.ndarray:
    """(H, N) |sin(angle)| < sin_thr for VP hypotheses vs unit-normal segment lines.

    With l the segment's line (unit normal) and d the midpoint->VP direction,
    sin(angle) = (l . v) / |d|, and |d|^2 expands into matrix products (no (H, N, 2) arrays).
    """
    h = hyp.astype(np.float32)
    cr = h @ lines.astype(np.float32).T
    dot = h[:, :2] @ mid.astype(np.float32).T
    m2 = (mid.astype(np.float32) ** 2).sum(1)
    w = h[:, 2:3]
    nd2 = (h[:, :2] ** 2).sum(1, keepdims=True) - 2 * w * dot + w * w * m2[None]
    return (cr * cr < np.float32(sin_thr**2) * nd2) & (nd2 > 1e-12)


def segment_vp_residuals(segments: np.ndarray, vps: np.ndarray) -> np.ndarray:
    """Angle (deg) between each segment and the line from its midpoint to each VP; (N, K)."""
    seg = np.asarray(segments, np.float64)
    vps = np.atleast_2d(np.asarray(vps, np.float64))
    if len(seg) == 0 or vps.size == 0:
        return np.zeros((len(seg), len(vps) if vps.size else 0))
    mid = segment_midpoints(seg)
    d = seg[:, 2:4] - seg[:, 0:2]
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    s = _sin_residuals(mid, u, normalize_homogeneous(vps))
    return np.degrees(np.arcsin(np.clip(s, 0, 1))).T


def _refine(
    lines: np.ndarray, w: np.ndarray, mid: np.ndarray | None = None, iters: int = 3
) -> np.ndarray:
    """Least-squares VP of unit-normal lines (N, 3): argmin_|v|=1 sum w sin^2(angle).

    Starts from the algebraic solution (sum w (l.v)^2), then reweights by 1/|d|^2 with d the
    midpoint->VP direction, so that the residual becomes the sine of the segment angle.
    """
    a = (lines * w[:, None]).T @ lines
    v = np.linalg.eigh(a)[1][:, 0]
    if mid is None:
        return v
    for _ in range(iters):
        d2 = (v[0] - v[2] * mid[:, 0]) ** 2 + (v[1] - v[2] * mid[:, 1]) ** 2
        ww = w / np.maximum(d2, 1e-12)
        ww = ww / ww.max()
        v = np.linalg.eigh((lines * ww[:, None]).T @ lines)[1][:, 0]
    return v


def _tilt_from_vertical(seg: np.ndarray) -> np.ndarray:
    """Image-plane angle (deg, 0..90) between each segment and the image vertical."""
    d = seg[:, 2:4] - seg[:, 0:2]
    return np.degrees(np.arctan2(np.abs(d[:, 0]), np.abs(d[:, 1])))


def _normalized_segments(seg: np.ndarray, image_size: tuple[int, int], cfg: dict) -> dict:
    """Segments in the similarity-normalised frame: T, lines, midpoints, unit directions, RANSAC
    weights (length x confidence) and refinement weights (also x length**refine_length_power,
    since the angle noise of a segment falls as 1 / length)."""
    n = len(seg)
    T = _similarity(image_size)
    p1 = np.c_[seg[:, 0:2], np.ones(n)] @ T.T
    p2 = np.c_[seg[:, 2:4], np.ones(n)] @ T.T
    lines = np.cross(p1, p2)
    lines /= np.maximum(np.linalg.norm(lines[:, :2], axis=1, keepdims=True), 1e-12)
    d = p2[:, :2] - p1[:, :2]
    length = segment_lengths(seg)
    weight = length * (np.clip(seg[:, 4], 0.05, None) if seg.shape[1] > 4 else 1.0)
    return {
        "T": T,
        "lines": lines,
        "mid": 0.5 * (p1[:, :2] + p2[:, :2]),
        "u": d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12),
        "weight": weight,
        "rweight": weight * length ** cfg["refine_length_power"],
    }


def _ransac_vp(
    s: dict, idx: np.ndarray, rng: np.random.Generator, sin_thr: float, cfg: dict
) -> tuple[np.ndarray, np.ndarray] | None:
    """One round of sequential RANSAC on the free segments idx: (VP, its inliers) or None."""
    lines, mid, weight, rweight = s["lines"], s["mid"], s["weight"], s["rweight"]
    p = weight[idx] / weight[idx].sum()
    pairs = rng.choice(idx, size=(cfg["num_hypotheses"], 2), p=p)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    hyp = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])
    hn = np.linalg.norm(hyp, axis=1)
    hyp = hyp[hn > 1e-9] / hn[hn > 1e-9, None]
    if len(hyp) == 0:
        return None
    inl_mask = _inlier_mask(hyp, lines[idx], mid[idx], sin_thr)  # (H, |idx|)
    scores = inl_mask.astype(np.float32) @ weight[idx].astype(np.float32)
    best = int(np.argmax(scores))
    v = hyp[best]
    inl = idx[inl_mask[best]]
    for _ in range(cfg["refine_iters"]):
        if len(inl) < 2:
            break
        v = _refine(lines[inl], rweight[inl], mid[inl])
        r = _sin_residuals(mid[idx], s["u"][idx], v[None])[0]
        inl = idx[r < sin_thr]
    return v, inl


def estimate_vanishing_points(
    segments: np.ndarray,
    image_size: tuple[int, int],
    K: np.ndarray | None = None,
    conf: dict | None = None,
) -> VanishingPoints:
    """Sequential-RANSAC vanishing points of (N, >=4) segments; image_size is (W, H)."""
    cfg = {**default_vp_conf(), **(conf or {})}
    seg = np.asarray(segments, np.float64).reshape(
        -1, np.shape(segments)[-1] if len(segments) else 5
    )
    n = len(seg)
    labels = np.full(n, -1, np.int64)
    if n < 2:
        logger.info("estimate_vanishing_points: %d segments, no vanishing point", n)
        return VanishingPoints(segment_labels=labels)
    rng = np.random.default_rng(cfg["seed"])
    s = _normalized_segments(seg, image_size, cfg)
    sin_thr = np.sin(np.radians(cfg["inlier_angle"]))
    min_inl = max(cfg["min_inliers"], int(np.ceil(cfg["min_inlier_ratio"] * n)))
    found: list[np.ndarray] = []
    counts: list[int] = []
    free = np.ones(n, bool)
    while len(found) < cfg["max_vps"]:
        idx = np.flatnonzero(free)
        if len(idx) < max(2, min_inl):
            break
        res = _ransac_vp(s, idx, rng, sin_thr, cfg)
        if res is None or len(res[1]) < min_inl:
            break
        v, inl = res
        # merge with an already-found VP in (almost) the same direction
        near = [k for k, fv in enumerate(found) if _angle_deg(fv, v) < cfg["merge_angle"]]
        if near:
            k = near[0]
            members = np.r_[np.flatnonzero(labels == k), inl]
            found[k] = _refine(s["lines"][members], s["rweight"][members], s["mid"][members])
            labels[inl] = k
            counts[k] += len(inl)
        else:
            labels[inl] = len(found)
            found.append(v)
            counts.append(len(inl))
        free[inl] = False
    if not found:
        logger.info("estimate_vanishing_points: no vanishing point with >= %d inliers", min_inl)
        return VanishingPoints(segment_labels=labels)
    vps_px = normalize_homogeneous(np.array(found) @ np.linalg.inv(s["T"]).T)
    kinds = _classify(vps_px, seg, labels, image_size, K, cfg)
    keep = kinds >= 0
    remap = np.full(len(found) + 1, -1, np.int64)
    remap[np.flatnonzero(keep)] = np.arange(keep.sum())
    out = VanishingPoints(
        vps=vps_px[keep],
        kinds=kinds[keep].astype(np.int8),
        segment_labels=remap[labels],  # label -1 maps to remap[-1] == -1
        num_inliers=np.asarray(counts, np.int64)[keep],
    )
    logger.debug(
        "estimate_vanishing_points: %d VPs (kinds %s) from %d segments", len(out), out.kinds, n
    )
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (deg, modulo 180) between two unit homogeneous directions."""
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b))))))


def _classify(
    vps: np.ndarray,
    seg: np.ndarray,
    labels: np.ndarray,
    image_size: tuple[int, int],
    K: np.ndarray | None,
    cfg: dict,
) -> np.ndarray:
    """Kind per VP: 0 vertical, 1 horizontal, -1 neither (dropped)."""
    nv = len(vps)
    tilt = _tilt_from_vertical(seg)
    med = np.array(
        [np.median(tilt[labels == k]) if np.any(labels == k) else 45.0 for k in range(nv)]
    )
    cnt = np.bincount(labels[labels >= 0], minlength=nv)
    kinds = np.full(nv, -1, np.int64)
    # where the VP lies as seen from the image centre (angle to the image vertical axis)
    c = np.array([(image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0])
    dv = vps[:, :2] - vps[:, 2:3] * c
    pos = np.degrees(np.arctan2(np.abs(dv[:, 0]), np.abs(dv[:, 1])))
    vert_cand = np.flatnonzero((med < cfg["vertical_max_angle"]) & (pos < 45.0))
    if K is not None:
        dirs = vps @ np.linalg.inv(np.asarray(K, np.float64)).T
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    else:
        dirs = None
    vert = -1
    if not len(vert_cand) and dirs is not None:
        # tilted camera: with K, the vertical is the direction nearest the camera's y axis
        vert_cand = np.flatnonzero(np.abs(dirs[:, 1]) > np.cos(np.radians(60.0)))
    if len(vert_cand):
        vert = int(vert_cand[np.argmax(cnt[vert_cand])])
        kinds[vert] = VERTICAL
    for k in range(nv):
        if k == vert:
            continue
        if dirs is not None and vert >= 0:
            # intrinsics known: horizontal <=> orthogonal to the vertical direction
            ang = np.degrees(np.arccos(min(1.0, abs(float(dirs[k] @ dirs[vert])))))
            if abs(90.0 - ang) <= cfg["orthogonality_tol"]:
                kinds[k] = HORIZONTAL
        elif med[k] >= cfg["horizontal_min_angle"]:
            kinds[k] = HORIZONTAL
    dropped = np.flatnonzero(kinds < 0)
    if len(dropped):
        logger.debug("estimate_vanishing_points: dropped %d unclassified VPs", len(dropped))
    return kinds
