"""Compiled (numba) loops of guided matching: which points lie in a dilated convex support,
and the sub-matrix of the similarity that the NN pass searches again.

``inside_dilated`` is ``guided.in_support``'s test in one pass over (point, edge) without the
(N, V) temporaries, with numpy's float64 operations in numpy's order (the same booleans).
``gather_entries`` copies sim[rows][:, cols] without the (R·C) index array of a torch gather;
``candidate_similarity`` reads the similarity of each point's KD-tree candidates.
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
def candidate_similarity(
    sim: np.ndarray, rows: np.ndarray, cand: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """(P, k) sim[rows[p], cand[p, c]] where valid[p, c], else -inf (sim's dtype)."""
    n_p, k = cand.shape
    out = np.empty((n_p, k), sim.dtype)
    for p in range(n_p):
        for c in range(k):
            out[p, c] = sim[rows[p], cand[p, c]] if valid[p, c] else -np.inf
    return out
