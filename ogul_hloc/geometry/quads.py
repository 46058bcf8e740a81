"""Convex quad utilities: vectorized polygon IoU (Sutherland-Hodgman in numpy)."""

from __future__ import annotations

import numpy as np

__all__ = [
    "boxes_to_quads",
    "convex_intersection_area",
    "cross2d",
    "polygon_area",
    "quad_iou",
    "quads_to_boxes",
]


def boxes_to_quads(boxes_xyxy: np.ndarray) -> np.ndarray:
    """(M, 4) x0, y0, x1, y1 boxes -> (M, 4, 2) float32 quads TL, TR, BR, BL."""
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    x0, y0, x1, y1 = b.T
    return np.stack([np.c_[x0, y0], np.c_[x1, y0], np.c_[x1, y1], np.c_[x0, y1]], 1).astype(
        np.float32
    )


def quads_to_boxes(quads: np.ndarray) -> np.ndarray:
    """(M, 4, 2) quads -> (M, 4) enclosing axis-aligned boxes x0, y0, x1, y1."""
    q = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    return np.concatenate([q.min(1), q.max(1)], axis=1)


def cross2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of the 2D cross product of (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polygon_area(poly: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """Signed shoelace area of (..., V, 2) polygons; vertices beyond ``count`` are ignored."""
    p = np.asarray(poly, np.float64)
    v = p.shape[-2]
    if count is None:
        nxt = np.roll(p, -1, axis=-2)
        return 0.5 * np.sum(cross2d(p, nxt), axis=-1)
    idx = np.arange(v)
    valid = idx < count[..., None]
    nxt_idx = np.where(idx + 1 < count[..., None], idx + 1, 0)
    nxt = np.take_along_axis(p, np.broadcast_to(nxt_idx[..., None], p.shape), axis=-2)
    return 0.5 * np.sum(np.where(valid, cross2d(p, nxt), 0.0), axis=-1)


def convex_intersection_area(qa: np.ndarray, qb: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Area of the intersection of paired convex CCW quads (P, 4, 2) x (P, 4, 2).

    The intersection is the convex hull of the vertices of each quad inside the other and of
    the edge-edge crossings (at most 24 candidates, fixed size): candidates are sorted by
    angle around their mean and the polygon area is taken with the shoelace formula.
    Missing candidates repeat a valid one (zero-length edges add no area).
    """
    p_ = len(qa)
    ea = np.roll(qa, -1, axis=1) - qa  # (P, 4, 2) edge vectors
    eb = np.roll(qb, -1, axis=1) - qb
    # vertices of a inside b (left of / on every edge of b) and vice versa
    sa = cross2d(eb[:, None], qa[:, :, None] - qb[:, None])  # (P, 4a, 4b)
    sb = cross2d(ea[:, None], qb[:, :, None] - qa[:, None])  # (P, 4b, 4a)
    scale_a = np.linalg.norm(eb, axis=-1)[:, None] * eps
    scale_b = np.linalg.norm(ea, axis=-1)[:, None] * eps
    in_a = np.all(sa >= -scale_a, axis=2)
    in_b = np.all(sb >= -scale_b, axis=2)
    # edge-edge crossings: a_i + t ea_i = b_j + u eb_j
    r, sv = ea[:, :, None], eb[:, None]  # (P, 4, 1, 2), (P, 1, 4, 2)
    d = qb[:, None] - qa[:, :, None]  # (P, 4, 4, 2)
    den = cross2d(r, sv)
    ok_den = np.abs(den) > 1e-12
    den = np.where(ok_den, den, 1.0)
    t = cross2d(d, sv) / den
    u = cross2d(d, r) / den
    hit = ok_den & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    x = qa[:, :, None] + t[..., None] * r  # (P, 4, 4, 2)
    pts = np.concatenate([qa, qb, x.reshape(p_, 16, 2)], axis=1)  # (P, 24, 2)
    valid = np.concatenate([in_a, in_b, hit.reshape(p_, 16)], axis=1)
    n = valid.sum(1)
    first = np.argmax(valid, axis=1)
    fill = pts[np.arange(p_), first]
    pts = np.where(valid[..., None], pts, fill[:, None])
    c = pts.mean(1, keepdims=True)
    ang = np.arctan2(pts[..., 1] - c[..., 1], pts[..., 0] - c[..., 0])
    order = np.argsort(ang, axis=1)
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    return np.where(n >= 3, np.abs(polygon_area(pts)), 0.0)


def quad_iou(quads_a: np.ndarray, quads_b: np.ndarray, chunk: int = 16384) -> np.ndarray:
    """Polygon IoU of convex quads (N, 4, 2) x (M, 4, 2) -> (N, M) float64, vectorized."""
    qa = np.asarray(quads_a, np.float64).reshape(-1, 4, 2)
    qb = np.asarray(quads_b, np.float64).reshape(-1, 4, 2)
    n, m = len(qa), len(qb)
    out = np.zeros((n, m))
    if n == 0 or m == 0:
        return out
    # orient both counter-clockwise in the (x, y) frame (positive shoelace area)
    area_a, area_b = polygon_area(qa), polygon_area(qb)
    qa = np.where((area_a < 0)[:, None, None], qa[:, ::-1], qa)
    qb = np.where((area_b < 0)[:, None, None], qb[:, ::-1], qb)
    area_a, area_b = np.abs(area_a), np.abs(area_b)
    # bounding-box prefilter: only pairs whose boxes overlap are clipped
    ba, bb = quads_to_boxes(qa), quads_to_boxes(qb)
    ov = (
        (ba[:, None, 0] < bb[None, :, 2])
        & (bb[None, :, 0] < ba[:, None, 2])
        & (ba[:, None, 1] < bb[None, :, 3])
        & (bb[None, :, 1] < ba[:, None, 3])
    )
    ia, ib = np.nonzero(ov)
    for s in range(0, len(ia), chunk):
        i, j = ia[s : s + chunk], ib[s : s + chunk]
        inter = np.minimum(convex_intersection_area(qa[i], qb[j]), np.minimum(area_a[i], area_b[j]))
        union = area_a[i] + area_b[j] - inter
        out[i, j] = np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)
    return out
