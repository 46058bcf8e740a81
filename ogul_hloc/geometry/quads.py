"""Boxes and perspective quads: conversions, validity, areas and vectorized polygon IoU.

The one home of quad geometry: detection (fusion, evaluation), box matching and the geometry
layer all use these functions. Quads are (..., 4, 2) corners TL, TR, BR, BL in image pixels.
"""

from __future__ import annotations

import numpy as np

from .quad_kernels import intersection_areas, iou_pairs, valid_quads

__all__ = [
    "boxes_to_quads",
    "candidate_pairs",
    "convex_intersection_area",
    "cross2d",
    "is_valid_quad",
    "may_exceed_iou",
    "order_corners",
    "polygon_area",
    "quad_areas",
    "quad_iou",
    "quad_iou_pairs",
    "quads_to_boxes",
]


_NEXT4 = np.array([1, 2, 3, 0])  # the next corner (an index is cheaper than np.roll)


def boxes_to_quads(boxes_xyxy: np.ndarray) -> np.ndarray:
    """(M, 4) x0, y0, x1, y1 boxes -> (M, 4, 2) float32 quads TL, TR, BR, BL."""
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    x0, y0, x1, y1 = b.T
    return np.stack([np.c_[x0, y0], np.c_[x1, y0], np.c_[x1, y1], np.c_[x0, y1]], 1).astype(
        np.float32
    )


def quads_to_boxes(quads: np.ndarray) -> np.ndarray:
    """(..., 4, 2) quads -> (..., 4) float64 enclosing axis-aligned boxes x0, y0, x1, y1."""
    q = np.asarray(quads, np.float64)
    if q.ndim < 2 or q.shape[-2:] != (4, 2):
        return np.concatenate([q.min(-2), q.max(-2)], axis=-1)
    # four corners: elementwise min / max (a reduction over an axis of 4 is 10x slower)
    x, y = q[..., 0], q[..., 1]
    out = np.empty(q.shape[:-2] + (4,))
    sides = ((x, np.minimum), (y, np.minimum), (x, np.maximum), (y, np.maximum))
    for k, (v, f) in enumerate(sides):
        f(f(v[..., 0], v[..., 1]), f(v[..., 2], v[..., 3]), out=out[..., k])
    return out


def cross2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of the 2D cross product of (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polygon_area(poly: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """Signed shoelace area of (..., V, 2) polygons; vertices beyond ``count`` are ignored."""
    p = np.asarray(poly, np.float64)
    v = p.shape[-2]
    if count is None:
        nxt = p[..., _NEXT4 if v == 4 else np.r_[1:v, 0][:v], :]  # (no vertex: none)
        return 0.5 * np.sum(cross2d(p, nxt), axis=-1)
    idx = np.arange(v)
    valid = idx < count[..., None]
    nxt_idx = np.where(idx + 1 < count[..., None], idx + 1, 0)
    nxt = np.take_along_axis(p, np.broadcast_to(nxt_idx[..., None], p.shape), axis=-2)
    return 0.5 * np.sum(np.where(valid, cross2d(p, nxt), 0.0), axis=-1)


def convex_intersection_area(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Area of the intersection of paired convex CCW quads (P, 4, 2) x (P, 4, 2) (compiled,
    ``quad_kernels.intersection_area``)."""
    qa = np.ascontiguousarray(qa, np.float64).reshape(-1, 4, 2)
    return intersection_areas(qa, np.ascontiguousarray(qb, np.float64).reshape(-1, 4, 2))


def quad_areas(quads: np.ndarray) -> np.ndarray:
    """Absolute shoelace areas (M,) of quads (M, 4, 2)."""
    return np.abs(polygon_area(np.asarray(quads, np.float64).reshape(-1, 4, 2)))


def is_valid_quad(quads: np.ndarray, min_area: float = 1e-6) -> np.ndarray:
    """(M,) True for finite, strictly convex, positively oriented (TL,TR,BR,BL) quads."""
    q = np.ascontiguousarray(quads, np.float64).reshape(-1, 4, 2)
    return valid_quads(q, float(min_area))


def order_corners(quads: np.ndarray) -> np.ndarray:
    """(M, 4, 2) quads with their corners sorted by angle around the centre (any input order)."""
    q = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    d = q - q.mean(1, keepdims=True)
    order = np.argsort(np.arctan2(d[..., 1], d[..., 0]), axis=1)
    return np.take_along_axis(q, order[..., None], axis=1)


def may_exceed_iou(
    box_a: np.ndarray, box_b: np.ndarray, area_a: np.ndarray, area_b: np.ndarray, min_iou: float
) -> np.ndarray:
    """Whether quads with bounds box_a / box_b and areas area_a / area_b (broadcast) can have
    IoU above min_iou: IoU > t needs inter > t/(1+t)·(a + b), and inter <= the AABB overlap."""
    lo = np.maximum(box_a[..., :2], box_b[..., :2])
    hi = np.minimum(box_a[..., 2:], box_b[..., 2:])
    inter_ub = np.clip(hi - lo, 0, None).prod(-1)
    return (inter_ub > min_iou / (1 + min_iou) * (area_a + area_b)) & (inter_ub > 0)


def quad_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) IoU of elementwise pairs of (P,4,2) convex positively oriented quads (compiled)."""
    a = np.ascontiguousarray(a, np.float64).reshape(-1, 4, 2)
    return iou_pairs(a, np.ascontiguousarray(b, np.float64).reshape(-1, 4, 2))


def candidate_pairs(
    a: np.ndarray,
    b: np.ndarray,
    min_iou: float = 0.0,
    valid_a: np.ndarray | None = None,
    valid_b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) whose IoU may exceed min_iou, by an axis-aligned-box bound."""
    ba, bb = quads_to_boxes(a), quads_to_boxes(b)
    areas_a, areas_b = polygon_area(a), polygon_area(b)
    ok = may_exceed_iou(ba[:, None], bb[None], areas_a[:, None], areas_b[None], min_iou)
    if valid_a is not None:
        ok &= valid_a[:, None]
    if valid_b is not None:
        ok &= valid_b[None]
    return np.nonzero(ok)


def quad_iou(
    quads_a: np.ndarray,
    quads_b: np.ndarray,
    min_iou: float = 0.0,
    valid_only: bool = False,
    any_order: bool = False,
    chunk: int = 16384,
) -> np.ndarray:
    """Polygon IoU of convex quads (N, 4, 2) x (M, 4, 2) -> (N, M) float64, vectorized.

    Either orientation is accepted (quads are oriented counter-clockwise first); with
    ``valid_only`` quads that are not finite, strictly convex and positively oriented TL, TR,
    BR, BL (``is_valid_quad``) give 0; with ``any_order`` the corners are first sorted by angle
    (``order_corners``). Pairs that provably cannot exceed ``min_iou`` are reported as 0.
    """
    qa = np.asarray(quads_a, np.float64).reshape(-1, 4, 2)
    qb = np.asarray(quads_b, np.float64).reshape(-1, 4, 2)
    n, m = len(qa), len(qb)
    out = np.zeros((n, m))
    if n == 0 or m == 0:
        return out
    if any_order:
        qa, qb = order_corners(qa), order_corners(qb)
    ok_a = ok_b = None
    if valid_only:
        ok_a, ok_b = is_valid_quad(qa), is_valid_quad(qb)
        qa, qb = np.nan_to_num(qa), np.nan_to_num(qb)
    # orient both counter-clockwise in the (x, y) frame (positive shoelace area)
    area_a, area_b = polygon_area(qa), polygon_area(qb)
    qa = np.where((area_a < 0)[:, None, None], qa[:, ::-1], qa)
    qb = np.where((area_b < 0)[:, None, None], qb[:, ::-1], qb)
    area_a, area_b = np.abs(area_a), np.abs(area_b)
    # bounding-box prefilter: only pairs whose boxes may overlap enough are clipped
    ba, bb = quads_to_boxes(qa), quads_to_boxes(qb)
    ov = (
        (ba[:, None, 0] < bb[None, :, 2])
        & (bb[None, :, 0] < ba[:, None, 2])
        & (ba[:, None, 1] < bb[None, :, 3])
        & (bb[None, :, 1] < ba[:, None, 3])
    )
    if min_iou > 0:
        ov &= may_exceed_iou(ba[:, None], bb[None], area_a[:, None], area_b[None], min_iou)
    if valid_only:
        ov &= ok_a[:, None] & ok_b[None]
    ia, ib = np.nonzero(ov)
    for s in range(0, len(ia), chunk):
        i, j = ia[s : s + chunk], ib[s : s + chunk]
        inter = np.minimum(convex_intersection_area(qa[i], qb[j]), np.minimum(area_a[i], area_b[j]))
        union = area_a[i] + area_b[j] - inter
        out[i, j] = np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)
    return out
