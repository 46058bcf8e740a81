"""Compiled (numba) quad geometry, per quad or quad pair: validity, area, intersection, IoU.

The one implementation behind ``quads.is_valid_quad``, ``quads.convex_intersection_area`` and
``quads.quad_iou_pairs``, and the building blocks of the box-matching kernel. Compiled without
fastmath: every value is the one numpy's vectorized formulas gave, the sums taken in numpy's
order (4 terms left to right; 24 terms pairwise, in 8 partial sums).
"""

from __future__ import annotations

import math

import numba
import numpy as np

EPS = 1e-9  # tolerance of the inside and crossing tests, relative to an edge's length


@numba.njit(cache=True, error_model="numpy")
def quad_area(q: np.ndarray) -> float:
    """Signed shoelace area of one (4, 2) quad."""
    s = 0.0
    for k in range(4):
        n = (k + 1) % 4
        s += q[k, 0] * q[n, 1] - q[k, 1] * q[n, 0]
    return 0.5 * s


@numba.njit(cache=True, error_model="numpy")
def quad_is_valid(q: np.ndarray, min_area: float) -> bool:
    """Finite, strictly convex, positively oriented (TL, TR, BR, BL) and of area > min_area."""
    for k in range(4):
        if not (np.isfinite(q[k, 0]) and np.isfinite(q[k, 1])):
            return False
    scale = 0.0
    for k in range(4):  # the largest edge coordinate (its exact value: a max is exact)
        n = (k + 1) % 4
        scale = max(scale, abs(q[n, 0] - q[k, 0]), abs(q[n, 1] - q[k, 1]))
    s = max(scale, 1e-12)
    thr = 1e-9 * (s * s)
    for k in range(4):
        n, nn = (k + 1) % 4, (k + 2) % 4
        ex, ey = q[n, 0] - q[k, 0], q[n, 1] - q[k, 1]
        fx, fy = q[nn, 0] - q[n, 0], q[nn, 1] - q[n, 1]
        if not ex * fy - ey * fx > thr:
            return False
    return quad_area(q) > min_area


@numba.njit(cache=True, error_model="numpy")
def sum24(v: np.ndarray) -> float:
    """Sum of 24 values in numpy's pairwise order (8 partial sums of 3, then a tree)."""
    r0 = (v[0] + v[8]) + v[16]
    r1 = (v[1] + v[9]) + v[17]
    r2 = (v[2] + v[10]) + v[18]
    r3 = (v[3] + v[11]) + v[19]
    r4 = (v[4] + v[12]) + v[20]
    r5 = (v[5] + v[13]) + v[21]
    r6 = (v[6] + v[14]) + v[22]
    r7 = (v[7] + v[15]) + v[23]
    return ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))


@numba.njit(cache=True, error_model="numpy")
def edge_tolerances(q: np.ndarray, tol: np.ndarray) -> None:
    """The side tests' tolerances of a (4, 2) quad's edges, -(edge length * EPS), into tol (4,)."""
    for i in range(4):
        n = (i + 1) % 4
        tol[i] = -(math.hypot(q[n, 0] - q[i, 0], q[n, 1] - q[i, 1]) * EPS)


@numba.njit(cache=True, error_model="numpy")
def intersection_area(a: np.ndarray, b: np.ndarray, work: np.ndarray, order: np.ndarray) -> float:
    """Area of the intersection of two convex CCW (4, 2) quads (scratch: work (5, 24) float,
    order (24,) int): ``intersection_area_tol`` with their ``edge_tolerances``."""
    tol_a, tol_b = work[3, 16:20], work[3, 20:24]  # (read before the area overwrites them)
    edge_tolerances(a, tol_a)
    edge_tolerances(b, tol_b)
    return intersection_area_tol(a, b, tol_a, tol_b, work, order)


@numba.njit(cache=True, error_model="numpy", inline="always")
def intersection_area_tol(
    a: np.ndarray,
    b: np.ndarray,
    tol_a: np.ndarray,
    tol_b: np.ndarray,
    work: np.ndarray,
    order: np.ndarray,
) -> float:
    """``intersection_area`` given both quads' ``edge_tolerances`` tol_a, tol_b (4,).

    The intersection is the convex hull of the vertices of each quad inside the other and of
    the edge-edge crossings (at most 24 candidates): sorted by angle around their mean (absent
    candidates repeat the first present one), the shoelace formula gives its area.
    """
    px, py, ang, term = work[0], work[1], work[2], work[3]
    ok = work[4]  # 1.0 where a candidate is present
    eax, eay, ebx, eby = term[0:4], term[4:8], term[8:12], term[12:16]  # (term: free till the end)
    for i in range(4):  # edge vectors
        n = (i + 1) % 4
        eax[i], eay[i] = a[n, 0] - a[i, 0], a[n, 1] - a[i, 1]
        ebx[i], eby[i] = b[n, 0] - b[i, 0], b[n, 1] - b[i, 1]
    for i in range(4):  # a's vertex i inside b (left of or on every edge of b), and b's in a
        inside_a, inside_b = True, True
        for j in range(4):
            dx, dy = b[j, 0] - a[i, 0], b[j, 1] - a[i, 1]
            inside_a &= eby[j] * dx - ebx[j] * dy >= tol_b[j]
            dx, dy = b[i, 0] - a[j, 0], b[i, 1] - a[j, 1]
            inside_b &= eax[j] * dy - eay[j] * dx >= tol_a[j]
        px[i], py[i], ok[i] = a[i, 0], a[i, 1], 1.0 if inside_a else 0.0
        px[4 + i], py[4 + i], ok[4 + i] = b[i, 0], b[i, 1], 1.0 if inside_b else 0.0
    for i in range(4):  # edge crossings a_i + t ea_i = b_j + u eb_j
        for j in range(4):
            dx, dy = b[j, 0] - a[i, 0], b[j, 1] - a[i, 1]
            den = eax[i] * eby[j] - eay[i] * ebx[j]
            good = abs(den) > 1e-12
            if not good:
                den = 1.0
            t = (dx * eby[j] - dy * ebx[j]) / den
            u = (dx * eay[i] - dy * eax[i]) / den
            good &= (t >= -EPS) & (t <= 1 + EPS) & (u >= -EPS) & (u <= 1 + EPS)
            k = 8 + 4 * i + j
            px[k], py[k] = a[i, 0] + t * eax[i], a[i, 1] + t * eay[i]
            ok[k] = 1.0 if good else 0.0
    first, count = -1, 0
    for k in range(24):
        if ok[k] > 0:
            count += 1
            if first < 0:
                first = k
    if count < 3:
        return 0.0
    for k in range(24):
        if ok[k] == 0:
            px[k], py[k] = px[first], py[first]
    mx, my = sum24(px) / 24, sum24(py) / 24
    ang0 = math.atan2(py[first] - my, px[first] - mx)
    for k in range(24):  # an absent candidate is a copy of the first present one
        ang[k] = math.atan2(py[k] - my, px[k] - mx) if ok[k] > 0 else ang0
    for k in range(24):  # insertion sort of the angles (stable)
        v, m = ang[k], k
        while m > 0 and ang[order[m - 1]] > v:
            order[m] = order[m - 1]
            m -= 1
        order[m] = k
    for k in range(24):
        p, n = order[k], order[(k + 1) % 24]
        term[k] = px[p] * py[n] - py[p] * px[n]
    return abs(0.5 * sum24(term))


@numba.njit(cache=True, error_model="numpy")
def iou_pair(a: np.ndarray, b: np.ndarray, work: np.ndarray, order: np.ndarray) -> float:
    """IoU of two convex positively oriented (4, 2) quads (scratch: see intersection_area)."""
    return iou_of(intersection_area(a, b, work, order), quad_area(a), quad_area(b))


@numba.njit(cache=True, error_model="numpy")
def iou_of(inter: float, area_a: float, area_b: float) -> float:
    """IoU of two quads of areas area_a, area_b whose intersection has area inter."""
    union = (area_a + area_b) - inter
    return inter / max(union, 1e-12) if union > 0 else 0.0


@numba.njit(cache=True, error_model="numpy")
def valid_quads(q: np.ndarray, min_area: float) -> np.ndarray:
    """(M,) ``quad_is_valid`` of (M, 4, 2) quads."""
    out = np.zeros(len(q), np.bool_)
    for k in range(len(q)):
        out[k] = quad_is_valid(q[k], min_area)
    return out


@numba.njit(cache=True, error_model="numpy")
def intersection_areas(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """(P,) ``intersection_area`` of paired (P, 4, 2) quads."""
    out = np.zeros(len(qa))
    work, order = np.empty((5, 24)), np.empty(24, np.int64)
    for k in range(len(qa)):
        out[k] = intersection_area(qa[k], qb[k], work, order)
    return out


@numba.njit(cache=True, error_model="numpy")
def iou_pairs(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """(P,) ``iou_pair`` of paired (P, 4, 2) quads."""
    out = np.zeros(len(qa))
    work, order = np.empty((5, 24)), np.empty(24, np.int64)
    for k in range(len(qa)):
        out[k] = iou_pair(qa[k], qb[k], work, order)
    return out
