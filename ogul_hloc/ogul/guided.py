"""Homography-guided feature matching (Sec. 3.3) and the NN pass on the remaining features."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .. import logger
from ..geometry.quads import polygon_area
from ..utils.device import resolve_device
from ..utils.nn import normalize_descriptors, select_matches, topk_rows_cols
from .conf import stage_defaults
from .guided_kernels import best_two_candidates, gather_entries, inside_dilated
from .homography import homography_ok, project

# guided matching's defaults (keys documented in ``ogul.conf.default_conf``)
GUIDED_DEFAULTS = stage_defaults("guided", "homography")


def similarity_matrix(
    desc0: torch.Tensor, desc1: torch.Tensor, device: str | torch.device | None = "keep"
) -> torch.Tensor:
    """Cosine similarity (N0, N1) of D×N descriptors, computed exactly as ``nn_match`` does.

    ``device``: where to compute it and return it ("keep": where the descriptors lie; None:
    CUDA when available).
    """
    if device != "keep":
        dev = resolve_device(device)
        desc0, desc1 = desc0.to(dev), desc1.to(dev)
    return normalize_descriptors(desc0).t() @ normalize_descriptors(desc1)


# the last keypoint_tree results of this process, most recent first: a pair's verification and
# guided passes search the same keypoints of image 1, and an image is image 1 of many pairs
_TREES: list[tuple[np.ndarray, cKDTree]] = []
_MAX_TREES = 8


def keypoint_tree(kp: np.ndarray) -> tuple[np.ndarray, cKDTree]:
    """(points, KD-tree of them): keypoints as float64, non-finite ones moved far away (1e12).
    The last ``_MAX_TREES`` trees are reused while the points are equal. The points are not to
    be changed."""
    p = np.nan_to_num(np.asarray(kp, np.float64), nan=1e12, posinf=1e12, neginf=-1e12)
    for i, (q, tree) in enumerate(_TREES):
        if q.shape == p.shape and np.array_equal(q, p):
            _TREES.insert(0, _TREES.pop(i))
            return q, tree
    tree = cKDTree(p)
    _TREES.insert(0, (p, tree))
    del _TREES[_MAX_TREES:]
    return p, tree


def convex_hull(points: np.ndarray) -> np.ndarray:
    """(V, 2) counter-clockwise (in y-down: positively oriented) hull; degenerate input kept."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < 3:
        return pts
    try:
        hull = pts[ConvexHull(pts).vertices]
    except QhullError:
        return pts
    return hull if polygon_area(hull) >= 0 else hull[::-1]


def in_support(
    points: np.ndarray, hull: np.ndarray, margin_rel: float, margin_px: float
) -> np.ndarray:
    """(N,) True for points inside the hull dilated by margin_rel·sqrt(area) + margin_px."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) == 0 or len(hull) == 0:
        return np.zeros(len(pts), bool)
    if len(hull) < 3:
        d = np.linalg.norm(pts[:, None] - hull[None], axis=-1).min(1)
        return d <= margin_px + margin_rel * np.ptp(hull, axis=0).max(initial=0)
    margin = margin_rel * np.sqrt(max(float(polygon_area(hull)), 0.0)) + margin_px
    # signed distance to each edge line, positive inside for positively oriented polygons
    return inside_dilated(pts, np.asarray(hull, np.float64).reshape(-1, 2), float(margin))


def _best_in_radius(
    proj: np.ndarray,
    tree: cKDTree,
    sim: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    allowed: np.ndarray,
    r_search: float,
    max_candidates: int,
    distance_weight: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each projected point p, the most similar allowed tree point q within r among its
    ``max_candidates`` nearest: similarity sim[rows[p], cols[q]] (the nearest wins a tie).

    With ``distance_weight`` w the candidates are ranked by similarity - w·(d / r)², d the
    distance to the projection. Returns (tree index (P,), similarity of the best (P,) or -inf,
    similarity of the second best (P,) or -inf).
    """
    k = int(min(max_candidates, len(allowed)))
    dist, cand = tree.query(proj, k=k, distance_upper_bound=r_search)
    cand, dist = cand.reshape(len(proj), k), dist.reshape(len(proj), k)
    return best_two_candidates(
        sim, rows, cols, cand, dist, allowed, float(r_search), float(distance_weight)
    )


def guided_pass(
    kp0: np.ndarray,
    tree1: cKDTree,
    n1: int,
    sim: np.ndarray,
    H: np.ndarray,
    idx0: np.ndarray,
    used1: np.ndarray,
    r_search: float,
    ratio: float | None,
    max_candidates: int,
    mutual: bool = False,
    kp1: np.ndarray | None = None,
    distance_weight: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match features idx0 of image 0 to the most similar unused keypoint near their projection.

    With ``mutual`` the matched keypoint of image 1, projected back by H⁻¹, must find the same
    feature as its most similar among idx0 within r. Returns (i0, i1, similarity), one-to-one
    (many-to-one resolved by best similarity).
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    if len(idx0) == 0 or n1 == 0:
        return empty
    proj, w = project(H, kp0[idx0])
    good = (w > 0) & np.isfinite(proj).all(1)
    idx0, proj = idx0[good], proj[good]
    if len(idx0) == 0:
        return empty
    cols1 = np.arange(n1)
    j, best, second = _best_in_radius(
        proj, tree1, sim, idx0, cols1, ~used1, r_search, max_candidates, distance_weight
    )
    ok = np.isfinite(best)
    if ratio is not None:
        d1 = np.sqrt(np.clip(2 * (1 - best), 0, None))
        d2 = np.sqrt(np.clip(2 * (1 - second), 0, None))
        ok &= ~np.isfinite(second) | (d1 <= ratio * d2)
    i0, j, best = idx0[ok], j[ok], best[ok]
    if mutual and len(i0) and kp1 is not None:
        back, wb = project(np.linalg.inv(H), kp1[j])
        k0, b0, _ = _best_in_radius(
            np.nan_to_num(back),
            cKDTree(kp0[idx0]),
            sim.T,
            j,
            idx0,
            np.ones(len(idx0), bool),
            r_search,
            max_candidates,
            distance_weight,
        )
        keep = (wb > 0) & np.isfinite(b0) & (idx0[k0] == i0)
        i0, j, best = i0[keep], j[keep], best[keep]
    # one feature of image 1 per match: keep the most similar
    order = np.lexsort((i0, -best))
    _, first = np.unique(j[order], return_index=True)
    keep = order[first]
    return i0[keep], j[keep], best[keep].astype(np.float32)


def refine_on_matches(
    H: np.ndarray, p0: np.ndarray, p1: np.ndarray, support_pts: np.ndarray, conf: dict
) -> np.ndarray | None:
    """Robust homography on guided matches (USAC MAGSAC), accepted only if close to H and sane."""
    if len(p0) < max(conf["refine_min_matches"], 4):
        return None
    method = getattr(cv2, "USAC_MAGSAC", cv2.RANSAC)
    try:
        H_r, inl = cv2.findHomography(
            p0.astype(np.float64),
            p1.astype(np.float64),
            method,
            conf["refine_threshold"],
            maxIters=2000,
            confidence=0.999,
        )
    except cv2.error as e:
        logger.debug(f"Guided refinement failed: {e}")
        return None
    if H_r is None or inl is None or int(inl.sum()) < conf["refine_min_inliers"]:
        return None
    # matches spread uniformly in the search disc hit any model within the threshold by chance
    chance = len(p0) * min(1.0, (conf["refine_threshold"] / conf["r_search"]) ** 2)
    if int(inl.sum()) < conf["refine_significance"] * chance:
        return None
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    if not homography_ok(H_r[None], support_pts[None], **lim)[0]:
        return None
    a, _ = project(H, support_pts)
    b, _ = project(H_r, support_pts)
    if np.linalg.norm(a - b, axis=1).max() > conf["refine_max_shift"] * conf["r_search"]:
        return None
    return H_r / H_r[2, 2] if abs(H_r[2, 2]) > 1e-12 else H_r


def guided_matching(
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: np.ndarray,
    homographies: np.ndarray,
    hulls: list[np.ndarray],
    conf: dict | None = None,
    used0: np.ndarray | None = None,
    used1: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Guided matching with each homography inside its support hull, in the given order.

    Features flagged in ``used0`` / ``used1`` (already matched) are left out. Returns
    matches0 (N0,), scores0 (N0,) in [0, 1], homography (N0,) id or -1, the final
    homographies (refined where accepted) and refined (H,) flags.
    """
    conf = {**GUIDED_DEFAULTS, **(conf or {})}
    n0, n1 = len(kp0), len(kp1)
    m0 = np.full(n0, -1, np.int64)
    s0 = np.zeros(n0, np.float32)
    hid = np.full(n0, -1, np.int64)
    final_H = np.array(homographies, np.float64).reshape(-1, 3, 3)
    refined = np.zeros(len(final_H), np.uint8)
    out = {"matches0": m0, "scores0": s0, "homography": hid, "homographies": final_H}
    out["refined"] = refined
    if n0 == 0 or n1 == 0 or len(final_H) == 0:
        return out
    kp0 = np.asarray(kp0, np.float64)
    # non-finite keypoints: image 1 far away from any projection, image 0 outside any support
    kp1, tree1 = keypoint_tree(kp1)
    used0 = np.zeros(n0, bool) if used0 is None else np.asarray(used0, bool)
    used1 = np.zeros(n1, bool) if used1 is None else np.asarray(used1, bool).copy()
    args = (conf["guided_ratio_threshold"], conf["max_candidates"], conf["guided_mutual"], kp1)
    args = args + (conf["guided_distance_weight"],)
    for h, (H, hull) in enumerate(zip(final_H, hulls)):
        sel = np.nonzero(
            (m0 < 0)
            & ~used0
            & in_support(kp0, hull, conf["support_margin"], conf["support_margin_px"])
        )[0]
        i0, i1, s = guided_pass(kp0, tree1, n1, sim, H, sel, used1, conf["r_search"], *args)
        if conf["refine_guided"] and len(i0):
            H_r = refine_on_matches(H, kp0[i0], kp1[i1], hull, conf)
            if H_r is not None:
                r2 = conf["r_search_refined"]
                i0, i1, s = guided_pass(kp0, tree1, n1, sim, H_r, sel, used1, r2, *args)
                final_H[h] = H_r
                refined[h] = 1
        m0[i0] = i1
        s0[i0] = (s + 1) / 2
        hid[i0] = h
        used1[i1] = True
    return out


def _gather(sim: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """sim[rows][:, cols] of a host similarity, copied entry by entry (an index_select of whole
    rows or columns first copies, or strides over, far more than the sub-matrix)."""
    return torch.from_numpy(gather_entries(sim.numpy(), rows.numpy(), cols.numpy()))


def _top_on_remaining(
    sim: torch.Tensor,
    top_s: torch.Tensor | None,
    top_i: torch.Tensor | None,
    rows: torch.Tensor,
    cols: torch.Tensor,
    col_free: np.ndarray,
    k: int,
    transposed: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k (similarity, index) of the given rows of ``sim`` (of its columns if
    ``transposed``) over the free entries ``cols`` of the other axis.

    Rows whose precomputed full-matrix top-k partners are all free keep them (the maximum over a
    subset that contains the full maximum is the same); only the others are recomputed.
    """
    k = min(k, len(cols))
    if top_s is not None and top_s.shape[1] >= k and k > 0 and col_free.all():
        # every partner free: each row's list as it is (all rows: no gather at all)
        if len(rows) == len(top_s):
            return top_s[:, :k], top_i[:, :k]
        return top_s[rows, :k], top_i[rows, :k]
    s = torch.empty(len(rows), k, dtype=sim.dtype)
    i = torch.empty(len(rows), k, dtype=torch.long)
    dirty = torch.ones(len(rows), dtype=torch.bool)
    if top_s is not None and top_s.shape[1] >= k and k > 0:
        # the first k free partners in a row's sorted top list are its top k among the free
        ts, ti = top_s[rows], top_i[rows]
        free = torch.from_numpy(col_free)[ti]
        first = free & (free.cumsum(1) <= k)
        dirty = first.sum(1) < k
        clean = ~dirty
        s[clean] = ts[clean][first[clean]].view(-1, k)
        i[clean] = ti[clean][first[clean]].view(-1, k)
    if dirty.any() and k > 0:
        d = rows[torch.nonzero(dirty)[:, 0]]
        if transposed:  # the dirty columns x the free rows, reduced along dim 0
            ds, di = _gather(sim, cols, d).topk(k, dim=0)
            ds, di = ds.t(), di.t()
        else:
            ds, di = _gather(sim, d, cols).topk(k, dim=1)
        s[dirty], i[dirty] = ds, cols[di]
    return s, i


def nn_on_remaining(
    sim: torch.Tensor,
    used0: np.ndarray,
    used1: np.ndarray,
    ratio_threshold: float | None,
    distance_threshold: float | None,
    do_mutual_check: bool,
    top: tuple[torch.Tensor, ...] | None = None,
    full_top: Callable[[], tuple[torch.Tensor, ...]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """NN matching (as ``nn_match``) among the unused features, on a precomputed similarity.

    ``top`` = (row_s, row_i, col_s, col_i), the full matrix's sorted top-k (k ≥ 2) per row and
    per column (``nearest_neighbor.top2``, ``topk_rows_cols``): a row or column with enough
    unused partners in its list reuses it, so only the others are searched again. The result
    is NN on the sub-matrix of unused rows and columns (``nn_match`` when nothing is used),
    up to the order of exactly tied similarities. ``full_top()``, when given, makes those lists
    where nothing is used (on the similarity's device, ``ogul.match.TopK``).
    """
    n0, n1 = sim.shape
    out_m = torch.full((n0,), -1, dtype=torch.long)
    out_s = torch.zeros(n0, dtype=sim.dtype)
    free0, free1 = ~np.asarray(used0, bool), ~np.asarray(used1, bool)
    rem0 = torch.from_numpy(np.nonzero(free0)[0])
    rem1 = torch.from_numpy(np.nonzero(free1)[0])
    if len(rem0) == 0 or len(rem1) == 0:
        return out_m, out_s
    if top is None and free0.all() and free1.all():
        # nothing used: nn_match's own top-2 lists of the whole matrix (and its tie order: a
        # top-1, or a top-k of a copy reduced along dim 0, orders tied similarities otherwise)
        top = full_top() if full_top is not None else topk_rows_cols(sim, 2)
    k = 2 if ratio_threshold is not None else 1
    row_s, row_i, col_s, col_i = top if top is not None else (None,) * 4
    rs, ri = _top_on_remaining(sim, row_s, row_i, rem0, rem1, free1, k)
    m, s = select_matches(rs, ri, ratio_threshold, distance_threshold)
    if do_mutual_check:
        cs, ci = _top_on_remaining(sim, col_s, col_i, rem1, rem0, free0, k, True)
        mc, _ = select_matches(cs, ci, ratio_threshold, distance_threshold)
        back = torch.full((n1,), -1, dtype=torch.long)
        back[rem1] = mc
        ok = m >= 0
        ok[ok.clone()] = back[m[ok]] == rem0[ok]
        m = torch.where(ok, m, torch.full_like(m, -1))
        s = torch.where(ok, s, torch.zeros_like(s))
    out_m[rem0] = m
    out_s[rem0] = s.to(out_s.dtype)
    return out_m, out_s
