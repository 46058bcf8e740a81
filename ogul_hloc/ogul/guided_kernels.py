"""Compiled (numba) loops of guided matching: which points lie in a dilated convex support,
and the sub-matrix of the similarity that the NN pass searches again.

``inside_dilated`` is ``guided.in_support``'s test in one pass over (point, edge) without the
(N, V) temporaries, with numpy's float64 operations in numpy's order (the same booleans).
``gather_entries`` copies sim[rows][:, cols] without the (R·C) index array of a torch gather;
``best_two_candidates`` ranks each point's KD-tree candidates in one pass, without the (P, k)
similarity array and its partition.
Compiled once per environment (``cache=True``); ``verify_kernels.warm_up`` loads them.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def inside_dilated(points: np.ndarray, hull: np.ndarray, margin: float) -> np.ndarray:
    """(N,) True where the signed distance of points (N, 2) to every edge line of the
    positively oriented polygon hull (V, 2) is at least -margin (NaN: outside)."""
    n, v = len(points), len(hull)
    ex, ey, length = np.empty(v), np.empty(v), np.empty(v)
    for k in range(v):
        k1 = (k + 1) % v
        ex[k] = hull[k1, 0] - hull[k, 0]
        ey[k] = hull[k1, 1] - hull[k, 1]
        norm = np.sqrt(ex[k] * ex[k] + ey[k] * ey[k])
        length[k] = norm if (norm >= 1e-12 or norm != norm) else 1e-12  # np.maximum
    out = np.ones(n, np.bool_)
    for i in range(n):
        px, py = points[i, 0], points[i, 1]
        for k in range(v):
            cross = ex[k] * (py - hull[k, 1]) - ey[k] * (px - hull[k, 0])
            if not (cross / length[k] >= -margin):
                out[i] = False
                break
    return out


@numba.njit(cache=True)
def gather_entries(sim: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """sim[rows][:, cols] (R, C), a copy."""
    out = np.empty((len(rows), len(cols)), sim.dtype)
    for a in range(len(rows)):
        src, dst = sim[rows[a]], out[a]
        for b in range(len(cols)):
            dst[b] = src[cols[b]]
    return out


@numba.njit(cache=True)
def best_two_candidates(
    sim: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    cand: np.ndarray,
    dist: np.ndarray,
    allowed: np.ndarray,
    r_search: float,
    distance_weight: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point p, its best two KD-tree candidates c (cand[p, c] < len(allowed) and
    allowed there), ranked by sim[rows[p], cols[cand[p, c]]] - w (dist[p, c] / r)²; the
    nearest wins a tie. Returns (candidate (P,), 0 where none, similarity of the best (P,),
    of the second (P,), -inf where none)."""
    n_p, k = cand.shape
    n = len(allowed)
    j = np.zeros(n_p, np.int64)
    best = np.full(n_p, -np.inf, sim.dtype)
    second = np.full(n_p, -np.inf, sim.dtype)
    for p in range(n_p):
        row = sim[rows[p]]
        r1 = -np.inf
        r2 = -np.inf
        for c in range(k):
            q = cand[p, c]
            if q >= n or not allowed[q]:
                continue
            s = row[cols[q]]
            r = s
            if distance_weight != 0.0:
                d = dist[p, c] / r_search
                r = s - distance_weight * d * d
            if r > r1:
                r2, second[p] = r1, best[p]
                r1, best[p], j[p] = r, s, q
            elif r > r2:
                r2, second[p] = r, s
    return j, best, second
