"""Vectorized convex-quad geometry: orientation, convexity, area and IoU (Sutherland–Hodgman)."""

from __future__ import annotations

import numpy as np

MAX_VERTS = 8  # a convex quad clipped by a convex quad has at most 8 vertices


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of the 2D cross product of (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polygon_area(poly: np.ndarray) -> np.ndarray:
    """Signed shoelace area of (..., V, 2) polygons (positive for TL,TR,BR,BL in y-down images)."""
    nxt = np.roll(poly, -1, axis=-2)
    return 0.5 * _cross(poly, nxt).sum(-1)


def is_valid_quad(quads: np.ndarray, min_area: float = 1e-6) -> np.ndarray:
    """(M,) True for finite, strictly convex, positively oriented (TL,TR,BR,BL) quads."""
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    if len(quads) == 0:
        return np.zeros(0, bool)
    finite = np.isfinite(quads).all(axis=(1, 2))
    q = np.nan_to_num(quads)
    e = np.roll(q, -1, axis=1) - q  # edges v_i -> v_{i+1}
    turns = _cross(e, np.roll(e, -1, axis=1))  # (M, 4)
    scale = np.maximum(np.abs(e).max(axis=(1, 2)), 1e-12) ** 2
    convex = (turns > 1e-9 * scale[:, None]).all(1)
    return finite & convex & (polygon_area(q) > min_area)


def aabb(quads: np.ndarray) -> np.ndarray:
    """(..., 4) axis-aligned bounds x0, y0, x1, y1 of (..., 4, 2) quads."""
    return np.concatenate([quads.min(-2), quads.max(-2)], -1)


def convex_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) area of a[i] ∩ b[i] for (P,4,2) convex positively oriented quads (elementwise pairs)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    p = len(a)
    if p == 0:
        return np.zeros(0)
    poly = np.concatenate([a, np.repeat(a[:, 3:4], MAX_VERTS - 4, axis=1)], axis=1)
    n = np.full(p, 4)
    slots = np.arange(MAX_VERTS)
    rows = np.arange(p)[:, None]
    for e in range(4):
        c0 = b[:, e][:, None]  # (P,1,2)
        edge = (b[:, (e + 1) % 4] - b[:, e])[:, None]
        nxt_idx = (slots[None] + 1) % np.maximum(n, 1)[:, None]
        cur = poly
        nxt = poly[rows, nxt_idx]
        d_cur = _cross(edge, cur - c0)
        d_nxt = _cross(edge, nxt - c0)
        valid = slots[None] < n[:, None]
        in_cur, in_nxt = d_cur >= 0, d_nxt >= 0
        denom = d_cur - d_nxt
        t = np.where(in_cur != in_nxt, d_cur / np.where(denom == 0, 1.0, denom), 0.0)
        inter = cur + t[..., None] * (nxt - cur)
        out = np.stack([inter, nxt], axis=2).reshape(p, 2 * MAX_VERTS, 2)
        mask = np.stack([valid & (in_cur != in_nxt), valid & in_nxt], axis=2).reshape(p, -1)
        order = np.argsort(~mask, axis=1, kind="stable")[:, :MAX_VERTS]
        n = np.minimum(mask.sum(1), MAX_VERTS)
        fill = np.minimum(slots[None], np.maximum(n - 1, 0)[:, None])
        poly = out[rows, order][rows, fill]
    area = polygon_area(poly)
    return np.where(n >= 3, np.maximum(area, 0.0), 0.0)


def quad_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) IoU of elementwise pairs of (P,4,2) convex positively oriented quads."""
    inter = convex_intersection_area(a, b)
    union = polygon_area(np.asarray(a, np.float64)) + polygon_area(np.asarray(b, np.float64))
    union = union - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def candidate_pairs(
    a: np.ndarray, b: np.ndarray, min_iou: float = 0.0, valid_a=None, valid_b=None
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) whose IoU may exceed min_iou, by an axis-aligned-box bound."""
    ba, bb = aabb(a), aabb(b)
    lo = np.maximum(ba[:, None, :2], bb[None, :, :2])
    hi = np.minimum(ba[:, None, 2:], bb[None, :, 2:])
    inter_ub = np.clip(hi - lo, 0, None).prod(-1)
    areas_a, areas_b = polygon_area(a), polygon_area(b)
    # IoU > t  =>  inter > t / (1 + t) * (area_a + area_b), and inter <= AABB intersection
    need = min_iou / (1 + min_iou) * (areas_a[:, None] + areas_b[None])
    ok = (inter_ub > need) & (inter_ub > 0)
    if valid_a is not None:
        ok &= valid_a[:, None]
    if valid_b is not None:
        ok &= valid_b[None]
    return np.nonzero(ok)


def quad_iou(a: np.ndarray, b: np.ndarray, min_iou: float = 0.0) -> np.ndarray:
    """(N, M) IoU of all pairs of (N,4,2) and (M,4,2) quads; invalid quads give 0.

    Pairs that provably cannot exceed ``min_iou`` are skipped and reported as 0.
    """
    a = np.asarray(a, np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, np.float64).reshape(-1, 4, 2)
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    a, b = np.nan_to_num(a), np.nan_to_num(b)
    i, j = candidate_pairs(a, b, min_iou, is_valid_quad(a), is_valid_quad(b))
    out[i, j] = quad_iou_pairs(a[i], b[j])
    return out
