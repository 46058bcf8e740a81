"""Convex-quad checks and IoU for box matching, on the polygon primitives of geometry.quads."""

from __future__ import annotations

import numpy as np

from ..geometry.quads import convex_intersection_area, cross2d, polygon_area


def is_valid_quad(quads: np.ndarray, min_area: float = 1e-6) -> np.ndarray:
    """(M,) True for finite, strictly convex, positively oriented (TL,TR,BR,BL) quads."""
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    if len(quads) == 0:
        return np.zeros(0, bool)
    finite = np.isfinite(quads).all(axis=(1, 2))
    q = np.nan_to_num(quads)
    e = np.roll(q, -1, axis=1) - q  # edges v_i -> v_{i+1}
    turns = cross2d(e, np.roll(e, -1, axis=1))  # (M, 4)
    scale = np.maximum(np.abs(e).max(axis=(1, 2)), 1e-12) ** 2
    convex = (turns > 1e-9 * scale[:, None]).all(1)
    return finite & convex & (polygon_area(q) > min_area)


def aabb(quads: np.ndarray) -> np.ndarray:
    """(..., 4) axis-aligned bounds x0, y0, x1, y1 of (..., 4, 2) quads."""
    return np.concatenate([quads.min(-2), quads.max(-2)], -1)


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
    areas_a, areas_b = polygon_area(a), polygon_area(b)
    ok = may_exceed_iou(ba[:, None], bb[None], areas_a[:, None], areas_b[None], min_iou)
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
