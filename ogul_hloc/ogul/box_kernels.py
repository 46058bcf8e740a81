"""Compiled (numba) loops of box matching: hypothesis scoring and one-to-one greedy selection.

``score_pairs`` is ``object_matching.score_hypotheses``'s work in one loop over (hypothesis,
image-0 box); ``greedy_pairs`` the greedy selection of ``greedy_one_to_one``; ``top_k_rows``
the box-descriptor top-k of ``top_k_stable``; ``alone_boxes`` and ``stack_box`` build the
layers of ``BoxIndex``'s label map. Compiled once per environment (``cache=True``) and loaded
on the first call of a process: ``warm_up`` makes that call on a tiny input, where a matcher is
built, so that no pair pays for it.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from ..geometry.quad_kernels import (
    edge_tolerances,
    intersection_area_tol,
    intersection_areas,
    iou_of,
    iou_pairs,
    quad_area,
    quad_is_valid,
    valid_quads,
)
from .homography_kernels import dlt_normal_equations, homographies_ok, quad_homographies

_FIRST_CALL_S: list[float] = []  # seconds of this process's first call (compile or load)


@numba.njit(cache=True, error_model="numpy")
def _grow(a: np.ndarray, n: int) -> np.ndarray:
    """a, with room for at least n entries (doubling)."""
    if n <= len(a):
        return a
    out = np.empty(max(n, 2 * len(a)), a.dtype)
    out[: len(a)] = a
    return out


@numba.njit(cache=True, error_model="numpy")
def label_cell(x: float, y: float, origin: np.ndarray, cell: float, h: int, w: int) -> int:
    """Flat index (row * w + column) of the label-map cell holding point (x, y); -1 outside."""
    gx = np.floor((x - origin[0]) / cell + 0.5)
    gy = np.floor((y - origin[1]) / cell + 0.5)
    if not ((gx >= 0) & (gx < w) & (gy >= 0) & (gy < h)):  # NaN: outside
        return -1
    return int(gy) * w + int(gx)


@numba.njit(cache=True, error_model="numpy")
def lookup_labels(
    points: np.ndarray, labels: np.ndarray, origin: np.ndarray, cell: float
) -> np.ndarray:
    """(P, layers) labels of the cells holding (P, 2) points, -1 outside the map."""
    n_layers, h, w = labels.shape
    flat = labels.reshape(n_layers, h * w)
    out = np.full((len(points), n_layers), -1, np.int64)
    for p in range(len(points)):
        c = label_cell(points[p, 0], points[p, 1], origin, cell, h, w)
        if c >= 0:
            for layer in range(n_layers):
                out[p, layer] = flat[layer, c]
    return out


@numba.njit(cache=True, error_model="numpy")
def alone_boxes(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(B,) whether each box's cell bounds [p0, p1) (B, 2) meet no earlier box's."""
    alone = np.ones(len(p0), np.bool_)
    for b in range(len(p0)):
        for a in range(b):
            if p0[a, 0] < p1[b, 0] and p0[b, 0] < p1[a, 0]:
                if p0[a, 1] < p1[b, 1] and p0[b, 1] < p1[a, 1]:
                    alone[b] = False
                    break
    return alone


@numba.njit(cache=True, error_model="numpy")
def stack_box(labels: np.ndarray, drawn: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> int:
    """Box k's cells (``drawn == k`` within [lo, hi), x then y) onto each cell's first free
    layer of ``labels`` (L, h, w), cleared from ``drawn``; returns the layers that needs (when
    more than L, nothing is changed)."""
    n_layers = labels.shape[0]
    need = 0
    for y in range(lo[1], hi[1]):
        for x in range(lo[0], hi[0]):
            if drawn[y, x] == k:
                d = 0
                while d < n_layers and labels[d, y, x] >= 0:
                    d += 1
                need = max(need, d + 1)
    if need > n_layers:
        return need
    for y in range(lo[1], hi[1]):
        for x in range(lo[0], hi[0]):
            if drawn[y, x] == k:
                d = 0
                while labels[d, y, x] >= 0:
                    d += 1
                labels[d, y, x] = k
                drawn[y, x] = -1
    return need


@numba.njit(cache=True, error_model="numpy")
def _under_probes(
    pq: np.ndarray,
    flat: np.ndarray,
    h: int,
    w: int,
    origin: np.ndarray,
    cell: float,
    valid1: np.ndarray,
    found: np.ndarray,
) -> int:
    """The valid boxes of the (layers, h * w) label map ``flat`` under a quad's centre and its
    points halfway to the corners, each once and in increasing order, into ``found``; returns
    how many. A cell's layers are filled from the first (``BoxIndex``): its first free layer
    ends its boxes."""
    n_layers = flat.shape[0]
    cx = (((pq[0, 0] + pq[1, 0]) + pq[2, 0]) + pq[3, 0]) / 4
    cy = (((pq[0, 1] + pq[1, 1]) + pq[2, 1]) + pq[3, 1]) / 4
    n = 0
    for p in range(5):
        x, y = (cx, cy) if p == 0 else (0.5 * (cx + pq[p - 1, 0]), 0.5 * (cy + pq[p - 1, 1]))
        c = label_cell(x, y, origin, cell, h, w)
        if c < 0:
            continue
        for layer in range(n_layers):
            j = flat[layer, c]
            if j < 0:
                break
            if not valid1[j]:
                continue
            m = n  # insert j in order, once
            while m > 0 and found[m - 1] > j:
                m -= 1
            if m > 0 and found[m - 1] == j:
                continue
            for k in range(n, m, -1):
                found[k] = found[k - 1]
            found[m] = j
            n += 1
    return n


@numba.njit(cache=True, error_model="numpy")
def score_pairs(
    H: np.ndarray,
    quads0: np.ndarray,
    sel0: np.ndarray,
    quads1: np.ndarray,
    valid1: np.ndarray,
    box1: np.ndarray,
    labels: np.ndarray,
    origin: np.ndarray,
    cell: float,
    class0: np.ndarray,
    class1: np.ndarray,
    iou_threshold: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(hyp, i0, i1, iou) with IoU(H[hyp] quads0[i0], quads1[i1]) > iou_threshold, by hypothesis,
    then i0 in ``sel0``'s order, then i1: see ``object_matching.score_hypotheses``.

    Candidates i1 are the ``valid1`` boxes of the label map (``BoxIndex.labels``, origin, cell)
    under the projection's probes, of the same class (class0 (M0,) / class1 (M1,); empty: no
    classes) and whose bounds ``box1`` overlap enough (``quads.may_exceed_iou``); the projected
    quad must be in front (w > 0), meet the bounds of the ``valid1`` boxes and be valid.
    """
    m1 = len(quads1)
    area1, tol1, tol0 = np.empty(m1), np.empty((m1, 4)), np.empty(4)
    reach = np.array([np.inf, np.inf, -np.inf, -np.inf])  # x0, y0, x1, y1 of the valid boxes
    for j in range(m1):
        area1[j] = quad_area(quads1[j])
        edge_tolerances(quads1[j], tol1[j])
        for k in range(4):  # (a NaN bound makes the reach NaN, as numpy's min / max do)
            v = box1[j, k]
            if valid1[j] and not np.isnan(reach[k]):
                if np.isnan(v) or (v < reach[k] if k < 2 else v > reach[k]):
                    reach[k] = v
    ratio = iou_threshold / (1 + iou_threshold)
    use_classes = len(class0) > 0
    pq = np.empty((4, 2))
    work, order = np.empty((5, 24)), np.empty(24, np.int64)
    n_layers, h1, w1 = labels.shape
    flat = labels.reshape(n_layers, h1 * w1)  # (once: a reshape per projection costs more)
    found = np.empty(5 * n_layers, np.int64)
    cap = 64
    hyp, i0s, i1s = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
    ious = np.empty(cap)
    n_out = 0
    for h in range(len(H)):
        for s in range(len(sel0)):
            i0 = sel0[s]
            front = True
            for k in range(4):
                x, y = quads0[i0, k, 0], quads0[i0, k, 1]
                w = (H[h, 2, 0] * x + H[h, 2, 1] * y) + H[h, 2, 2]
                front &= w > 0
                safe = 1e-12 if abs(w) < 1e-12 else w
                pq[k, 0] = ((H[h, 0, 0] * x + H[h, 0, 1] * y) + H[h, 0, 2]) / safe
                pq[k, 1] = ((H[h, 1, 0] * x + H[h, 1, 1] * y) + H[h, 1, 2]) / safe
            if not front or not quad_is_valid(pq, 1e-6):  # (valid: finite, so the bounds are)
                continue
            bx0 = min(min(pq[0, 0], pq[1, 0]), min(pq[2, 0], pq[3, 0]))
            by0 = min(min(pq[0, 1], pq[1, 1]), min(pq[2, 1], pq[3, 1]))
            bx1 = max(max(pq[0, 0], pq[1, 0]), max(pq[2, 0], pq[3, 0]))
            by1 = max(max(pq[0, 1], pq[1, 1]), max(pq[2, 1], pq[3, 1]))
            if not (bx1 > reach[0] and by1 > reach[1] and bx0 < reach[2] and by0 < reach[3]):
                continue
            area0 = quad_area(pq)
            n_found = _under_probes(pq, flat, h1, w1, origin, cell, valid1, found)
            tol0_ready = False  # (the projection's edge tolerances, at its first IoU)
            for f in range(n_found):
                j = found[f]
                if use_classes and class0[i0] != class1[j]:
                    continue
                ux = max(min(bx1, box1[j, 2]) - max(bx0, box1[j, 0]), 0.0)
                uy = max(min(by1, box1[j, 3]) - max(by0, box1[j, 1]), 0.0)
                bound = ux * uy
                if not (bound > ratio * (area0 + area1[j]) and bound > 0):
                    continue
                if not tol0_ready:
                    edge_tolerances(pq, tol0)
                    tol0_ready = True
                inter = intersection_area_tol(pq, quads1[j], tol0, tol1[j], work, order)
                iou = iou_of(inter, area0, area1[j])
                if not iou > iou_threshold:
                    continue
                if n_out == len(hyp):
                    hyp, i0s = _grow(hyp, n_out + 1), _grow(i0s, n_out + 1)
                    i1s, ious = _grow(i1s, n_out + 1), _grow(ious, n_out + 1)
                hyp[n_out], i0s[n_out], i1s[n_out], ious[n_out] = h, i0, j, iou
                n_out += 1
    return hyp[:n_out].copy(), i0s[:n_out].copy(), i1s[:n_out].copy(), ious[:n_out].copy()


@numba.njit(cache=True, error_model="numpy")
def top_k_rows(sim: np.ndarray, k: int) -> np.ndarray:
    """(M, min(k, N)) each row's largest columns of (M, N) ``sim``, largest first, the lower
    column first on ties and NaN last: the order of ``np.argsort(-sim, kind="stable")``."""
    m, n = sim.shape
    k = max(min(k, n), 0)
    out = np.empty((m, k), np.int64)
    vals = np.empty(k)
    for r in range(m if k > 0 else 0):
        filled = 0
        for j in range(n):
            v = sim[r, j]
            if filled == k:  # j goes in only before the last kept column (ties: after it)
                last = vals[k - 1]
                if not (v > last or (np.isnan(last) and not np.isnan(v))):
                    continue
                pos = k - 1
            else:
                pos = filled
                filled += 1
            while pos > 0:
                prev = vals[pos - 1]
                if not (v > prev or (np.isnan(prev) and not np.isnan(v))):
                    break
                vals[pos], out[r, pos] = prev, out[r, pos - 1]
                pos -= 1
            vals[pos], out[r, pos] = v, j
    return out


@numba.njit(cache=True, error_model="numpy")
def greedy_pairs(
    hyp: np.ndarray, i0: np.ndarray, i1: np.ndarray, order: np.ndarray, n_hyp: int, m0: int, m1: int
) -> np.ndarray:
    """Per hypothesis, one-to-one pairs taken greedily in ``order`` (best first)."""
    keep = np.zeros(len(hyp), np.bool_)
    taken0 = np.zeros(n_hyp * m0, np.bool_)
    taken1 = np.zeros(n_hyp * m1, np.bool_)
    for r in order:
        k0, k1 = hyp[r] * m0 + i0[r], hyp[r] * m1 + i1[r]
        if not taken0[k0] and not taken1[k1]:
            keep[r] = True
            taken0[k0] = True
            taken1[k1] = True
    return keep


def warm_up() -> float:
    """Run the box stage's kernels (and the quad kernels of ``geometry.quads``) once on a tiny
    input, which compiles them or loads them from the cache; the seconds this process's first
    call took (later calls run nothing)."""
    if not _FIRST_CALL_S:
        t = time.perf_counter()
        q = np.array([[[0.0, 0], [4, 0], [4, 4], [0, 4]], [[1.0, 1], [5, 1], [5, 5], [1, 5]]])
        H = np.eye(3)[None].repeat(2, 0)
        labels = np.full((1, 8, 8), -1, np.int32)
        labels[0, 1:3, 1:3] = 0
        none = np.zeros(0, np.int64)
        box = np.array([[0.0, 0, 4, 4], [1, 1, 5, 5]])
        r = score_pairs(
            H, q, np.arange(2), q, np.ones(2, bool), box, labels, np.array([-1.0, -1]), 2.0,
            none, none, 0.5
        )  # fmt: skip
        greedy_pairs(r[0], r[1], r[2], np.argsort(-r[3], kind="stable"), 2, 2, 2)
        top_k_rows(np.zeros((2, 2)), 1)
        cells = np.array([[0, 0], [1, 1]], np.int32)
        alone_boxes(cells, cells + 2), stack_box(labels, labels[0].copy(), cells[0], cells[1], 0)
        lookup_labels(q[0], labels, np.array([-1.0, -1]), 2.0)
        valid_quads(q, 1e-6), iou_pairs(q, q), intersection_areas(q, q)
        homographies_ok(H, q, 8.0, 50.0), quad_homographies(q, q)
        dlt_normal_equations(q, q, np.ones((2, 4), bool))
        _FIRST_CALL_S.append(time.perf_counter() - t)
    return _FIRST_CALL_S[0]
