"""Vanishing-point aligned boxes (OGuL section 3.1.1, "OA")."""

from __future__ import annotations

import numpy as np

from .. import logger
from .lines import segment_lengths
from .quads import boxes_to_quads, polygon_area
from .types import SceneGeometry
from .vanishing import HORIZONTAL, VERTICAL

__all__ = ["align_boxes", "default_align_conf", "box_vp_votes"]


def default_align_conf() -> dict:
    """Default configuration of :func:`align_boxes`."""
    return {
        "margin_rel": 1.0,  # box neighbourhood: box grown by this fraction of its size ...
        "margin_px": 10.0,  # ... and at least this many pixels on each side
        "min_votes": 2,  # segments needed to pick a VP
        "vertical_fallback": True,  # no vertical vote -> the image's strongest vertical VP
        "column_fallback": True,  # no horizontal vote -> the plane label of the box's column
        "max_shift_rel": 0.5,
        # "midpoint": the paper's lines through the box-edge midpoints; "inscribed": the same
        # VP lines shifted so that the quad is inscribed in the box (boxes enclose the object)
        "fit": "inscribed",
        "fit_iters": 8,
        "fit_tol": 0.5,  # px  # reject quads whose corners move > this x box diagonal
    }


def box_vp_votes(
    boxes_xyxy: np.ndarray, geom: SceneGeometry, conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Length-weighted and raw VP votes (M, K) of the segments around each box."""
    cfg = {**default_align_conf(), **(conf or {})}
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    nk = len(geom.vps)
    lab = geom.vps.segment_labels
    sel = lab >= 0
    if nk == 0 or not np.any(sel) or len(b) == 0:
        return np.zeros((len(b), nk)), np.zeros((len(b), nk), np.int64)
    seg = geom.segments[sel]
    ln = segment_lengths(seg)
    wh = b[:, 2:4] - b[:, 0:2]
    m = np.maximum(cfg["margin_rel"] * wh, cfg["margin_px"])
    lo, hi = b[:, 0:2] - m, b[:, 2:4] + m
    # the segment's point closest to the box centre must lie in the grown box
    c = 0.5 * (b[:, 0:2] + b[:, 2:4])
    p1, d = seg[:, 0:2], seg[:, 2:4] - seg[:, 0:2]
    t = ((c[:, None] - p1[None]) * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[None]
    near = p1[None] + np.clip(t, 0, 1)[..., None] * d[None]  # (M, N, 2)
    inside = np.all((near >= lo[:, None]) & (near <= hi[:, None]), axis=2)  # (M, N)
    onehot = np.eye(nk)[lab[sel]]  # (N, K)
    return (inside * ln[None]) @ onehot, (inside.astype(np.int64) @ onehot.astype(np.int64))


def _vp_quads(
    cx: np.ndarray,
    cy: np.ndarray,
    yt: np.ndarray,
    yb: np.ndarray,
    xl: np.ndarray,
    xr: np.ndarray,
    V: np.ndarray,
    Hh: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Quads: top/bottom lines through (cx, yt|yb) and Hh, left/right via (xl|xr, cy) and V."""
    one = np.ones(len(cx))
    top, bot = np.cross(np.c_[cx, yt, one], Hh), np.cross(np.c_[cx, yb, one], Hh)
    left, right = np.cross(np.c_[xl, cy, one], V), np.cross(np.c_[xr, cy, one], V)
    c = np.stack(
        [np.cross(top, left), np.cross(top, right), np.cross(bot, right), np.cross(bot, left)], 1
    )
    w = c[..., 2]
    finite = np.all(np.abs(w) > 1e-12, axis=1)
    return c[..., :2] / np.where(np.abs(w) > 1e-12, w, 1.0)[..., None], finite


def align_boxes(
    boxes_xyxy: np.ndarray, geom: SceneGeometry, conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjust axis-aligned boxes to VP-aligned quads; returns (quads, vp_ids, ok).

    ``quads`` (M, 4, 2) float32 TL, TR, BR, BL; ``vp_ids`` (M, 2) [vertical, horizontal] VP
    index or -1; ``ok`` (M,) False where a box passed through unchanged (no confident VP or a
    degenerate result).
    """
    cfg = {**default_align_conf(), **(conf or {})}
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    m = len(b)
    quads = boxes_to_quads(b)
    vp_ids = np.full((m, 2), -1, np.int16)
    ok = np.zeros(m, bool)
    if m == 0:
        return quads, vp_ids, ok
    kinds = geom.vps.kinds
    if len(kinds) == 0:
        logger.info("align_boxes: no vanishing points, %d boxes passed through", m)
        return quads, vp_ids, ok
    votes, counts = box_vp_votes(b, geom, cfg)
    big = -np.inf

    def pick(kind: int) -> np.ndarray:
        cols = kinds == kind
        v = np.where(cols[None] & (counts >= cfg["min_votes"]), votes, big)
        best = np.argmax(v, axis=1)
        return np.where(np.isfinite(v[np.arange(m), best]), best, -1)

    vv, vh = pick(VERTICAL), pick(HORIZONTAL)
    if cfg["column_fallback"] and geom.columns is not None and len(geom.columns):
        # no horizontal vote: the plane label of the column under the box centre
        col = np.clip(np.round(0.5 * (b[:, 0] + b[:, 2])).astype(int), 0, len(geom.columns) - 1)
        vh = np.where(vh < 0, geom.columns[col], vh)
    if cfg["vertical_fallback"] and geom.vertical_vp >= 0:
        vv = np.where(vv < 0, geom.vertical_vp, vv)
    has = (vv >= 0) & (vh >= 0)
    vp_ids[:, 0], vp_ids[:, 1] = vv, vh
    if not np.any(has):
        logger.debug("align_boxes: no box has a vertical and a horizontal VP (%d boxes)", m)
        return quads, vp_ids, ok
    V = geom.vps.vps[np.maximum(vv, 0)]  # (M, 3)
    Hh = geom.vps.vps[np.maximum(vh, 0)]
    cx, cy = 0.5 * (b[:, 0] + b[:, 2]), 0.5 * (b[:, 1] + b[:, 3])
    new, finite = _vp_quads(cx, cy, b[:, 1], b[:, 3], b[:, 0], b[:, 2], V, Hh)
    if cfg["fit"] == "inscribed":
        # move the four VP lines until the quad's enclosing box is the input box
        yt, yb, xl, xr = b[:, 1].copy(), b[:, 3].copy(), b[:, 0].copy(), b[:, 2].copy()
        for _ in range(cfg["fit_iters"]):
            q, fin = _vp_quads(cx, cy, yt, yb, xl, xr, V, Hh)
            q = np.where(fin[:, None, None], q, 0.0)
            lo, hi = q.min(1), q.max(1)
            xl, yt = xl + (b[:, 0] - lo[:, 0]), yt + (b[:, 1] - lo[:, 1])
            xr, yb = xr + (b[:, 2] - hi[:, 0]), yb + (b[:, 3] - hi[:, 1])
        q, fin = _vp_quads(cx, cy, yt, yb, xl, xr, V, Hh)
        err = np.abs(np.concatenate([q.min(1), q.max(1)], 1) - b).max(1)
        conv = fin & (err < cfg["fit_tol"])
        new = np.where(conv[:, None, None], q, new)
    diag = np.hypot(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    shift = np.linalg.norm(new - quads.astype(np.float64), axis=2).max(1)
    area = polygon_area(new)
    # convex with the same orientation as the input box (clockwise on screen: positive area)
    e = np.roll(new, -1, axis=1) - new
    cr = e[:, :, 0] * np.roll(e, -1, axis=1)[:, :, 1] - e[:, :, 1] * np.roll(e, -1, axis=1)[:, :, 0]
    convex = np.all(cr > 0, axis=1)
    good = has & finite & convex & (area > 0) & (shift <= cfg["max_shift_rel"] * diag)
    good &= np.all(np.isfinite(new), axis=(1, 2))
    quads[good] = new[good].astype(np.float32)
    ok[:] = good
    vp_ids[~good] = np.where(has[~good, None], vp_ids[~good], -1)
    if not np.all(good):
        logger.debug("align_boxes: %d / %d boxes passed through unchanged", (~good).sum(), m)
    return quads, vp_ids, ok
