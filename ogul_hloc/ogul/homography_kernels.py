"""Compiled (numba) sanity check of homographies over their support: ``homography.homography_ok``.

Per homography, one pass over its support points, stopping at the first failed test; the
condition number from a one-sided Jacobi SVD of the 3x3 matrix (relative accuracy near the
unit roundoff, so only a value within rounding of a limit can decide otherwise than LAPACK's).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def singular_values3(a: np.ndarray) -> tuple[float, float]:
    """Largest and smallest singular values of a 3x3 matrix (one-sided Jacobi; a is changed)."""
    for _ in range(30):
        rotated = False
        for p in range(2):
            for q in range(p + 1, 3):
                alpha = a[0, p] * a[0, p] + a[1, p] * a[1, p] + a[2, p] * a[2, p]
                beta = a[0, q] * a[0, q] + a[1, q] * a[1, q] + a[2, q] * a[2, q]
                gamma = a[0, p] * a[0, q] + a[1, p] * a[1, q] + a[2, p] * a[2, q]
                if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for r in range(3):
                    x, y = a[r, p], a[r, q]
                    a[r, p], a[r, q] = c * x - s * y, s * x + c * y
        if not rotated:
            break
    hi, lo = 0.0, math.inf
    for k in range(3):
        n = math.sqrt(a[0, k] * a[0, k] + a[1, k] * a[1, k] + a[2, k] * a[2, k])
        hi, lo = max(hi, n), min(lo, n)
    return hi, lo


@numba.njit(cache=True, error_model="numpy")
def _frame(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Hartley frame of points: centroid (cx, cy) and scale s (mean distance -> sqrt(2));
    no point: (0, 0, sqrt(2) / 1e-12)."""
    n = max(len(x), 1)
    cx = cy = d = 0.0
    for i in range(len(x)):
        cx += x[i]
        cy += y[i]
    cx, cy = cx / n, cy / n
    for i in range(len(x)):
        dx, dy = x[i] - cx, y[i] - cy
        d += math.sqrt(dx * dx + dy * dy)
    return cx, cy, math.sqrt(2.0) / max(d / n, 1e-12)


@numba.njit(cache=True, error_model="numpy")
def homographies_ok(
    H: np.ndarray, pts0: np.ndarray, max_scale: float, max_condition: float
) -> np.ndarray:
    """(B,) ``homography_ok`` of (B, 3, 3) homographies over (B, N, 2) support points."""
    nb, n = pts0.shape[0], pts0.shape[1]
    out = np.zeros(nb, np.bool_)
    if n == 0:  # no support: no Hartley frame
        return out
    x1, y1 = np.empty(n), np.empty(n)
    hn, tmp = np.empty((3, 3)), np.empty((3, 3))
    for b in range(nb):
        h = H[b]
        x, y = pts0[b, :, 0], pts0[b, :, 1]
        finite = True
        for k in range(9):
            finite &= math.isfinite(h[k // 3, k % 3])
        for i in range(n):
            finite &= math.isfinite(x[i]) and math.isfinite(y[i])
        if not finite:
            continue
        det = (
            h[0, 0] * (h[1, 1] * h[2, 2] - h[1, 2] * h[2, 1])
            - h[0, 1] * (h[1, 0] * h[2, 2] - h[1, 2] * h[2, 0])
            + h[0, 2] * (h[1, 0] * h[2, 1] - h[1, 1] * h[2, 0])
        )
        pos = neg = 0
        good = True
        for i in range(n):
            w = (h[2, 0] * x[i] + h[2, 1] * y[i]) + h[2, 2]
            pos += w > 0
            neg += w < 0
            wj = 1e-300 if abs(w) < 1e-300 else w
            detj = det / (wj * wj * wj)
            scale = math.sqrt(abs(detj))
            if not (detj > 0 and scale < max_scale and scale > 1.0 / max_scale):
                good = False
                break
            safe = 1e-12 if abs(w) < 1e-12 else w
            x1[i] = ((h[0, 0] * x[i] + h[0, 1] * y[i]) + h[0, 2]) / safe
            y1[i] = ((h[1, 0] * x[i] + h[1, 1] * y[i]) + h[1, 2]) / safe
        if not good or (pos != n and neg != n):
            continue
        cx0, cy0, s0 = _frame(x, y)
        cx1, cy1, s1 = _frame(x1, y1)
        for r in range(3):  # Hn = T1 H T0^-1, T = [[s, 0, -s c], [0, s, -s c], [0, 0, 1]]
            for c in range(3):
                v = h[r, c] / s0 if c < 2 else h[r, 0] * cx0 + h[r, 1] * cy0 + h[r, 2]
                tmp[r, c] = v
        for c in range(3):
            hn[0, c] = s1 * (tmp[0, c] - cx1 * tmp[2, c])
            hn[1, c] = s1 * (tmp[1, c] - cy1 * tmp[2, c])
            hn[2, c] = tmp[2, c]
        hi, lo = singular_values3(hn)
        cond = hi / max(lo, 1e-300)
        out[b] = np.isfinite(cond) and cond < max_condition
    return out


@numba.njit(cache=True, error_model="numpy")
def _solve8(a: np.ndarray, rhs: np.ndarray) -> float:
    """Solve the 8x8 system a x = rhs in place (x in rhs) by Gaussian elimination with partial
    pivoting; returns det(a) (0 where a pivot is exactly 0, rhs then undefined)."""
    det = 1.0
    for c in range(8):
        p = c
        for r in range(c + 1, 8):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if a[p, c] == 0.0:
            return 0.0
        if p != c:
            det = -det
            for k in range(8):
                a[c, k], a[p, k] = a[p, k], a[c, k]
            rhs[c], rhs[p] = rhs[p], rhs[c]
        det *= a[c, c]
        for r in range(c + 1, 8):
            f = a[r, c] / a[c, c]
            if f != 0.0:
                for k in range(c, 8):
                    a[r, k] -= f * a[c, k]
                rhs[r] -= f * rhs[c]
    for c in range(7, -1, -1):
        v = rhs[c]
        for k in range(c + 1, 8):
            v -= a[c, k] * rhs[k]
        rhs[c] = v / a[c, c]
    return det


@numba.njit(cache=True, error_model="numpy")
def quad_homographies(q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3, 3) homographies mapping the corners of (B, 4, 2) quads q0 onto q1, and ok (B,):
    ``homography.homography_from_quads``.

    Per quad: Hartley frames of both corner sets, the 8x8 DLT system with h33 = 1 in the
    normalised frames (h33 = 0 would send the centroid to infinity), ok where the corners are
    finite, |det| > 1e-9 and the solution is finite; then H = T1^-1 Hn T0, scaled to H[2,2] = 1
    (or to unit Frobenius norm, sign kept, where H[2,2] is ~0). A quad that is not ok gets the
    identity.
    """
    nb = q0.shape[0]
    H = np.zeros((nb, 3, 3))
    ok = np.zeros(nb, np.bool_)
    a, rhs, hn = np.empty((8, 8)), np.empty(8), np.empty(9)
    for b in range(nb):
        H[b, 0, 0] = H[b, 1, 1] = H[b, 2, 2] = 1.0
        finite = True
        for i in range(4):
            for j in range(2):
                finite &= math.isfinite(q0[b, i, j]) and math.isfinite(q1[b, i, j])
        if not finite:
            continue
        cx0, cy0, s0 = _frame(q0[b, :, 0], q0[b, :, 1])
        cx1, cy1, s1 = _frame(q1[b, :, 0], q1[b, :, 1])
        for i in range(4):  # x1 ~ H x0 in the frames: two rows per corner
            u, v = s0 * (q0[b, i, 0] - cx0), s0 * (q0[b, i, 1] - cy0)
            x, y = s1 * (q1[b, i, 0] - cx1), s1 * (q1[b, i, 1] - cy1)
            r = 2 * i
            a[r, 0], a[r, 1], a[r, 2] = 0.0, 0.0, 0.0
            a[r, 3], a[r, 4], a[r, 5] = -u, -v, -1.0
            a[r, 6], a[r, 7], rhs[r] = y * u, y * v, -y
            a[r + 1, 0], a[r + 1, 1], a[r + 1, 2] = u, v, 1.0
            a[r + 1, 3], a[r + 1, 4], a[r + 1, 5] = 0.0, 0.0, 0.0
            a[r + 1, 6], a[r + 1, 7], rhs[r + 1] = -x * u, -x * v, x
        det = _solve8(a, rhs)
        if not abs(det) > 1e-9:
            continue
        good = True
        for k in range(8):
            hn[k] = rhs[k]
            good &= math.isfinite(rhs[k])
        hn[8] = 1.0
        if not good:
            continue
        # T1^-1 Hn T0 with T = [[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]]
        fro = 0.0
        for r in range(3):
            for c in range(3):
                t = (
                    hn[3 * r + c] * s0
                    if c < 2
                    else hn[3 * r + 2] - s0 * (hn[3 * r] * cx0 + hn[3 * r + 1] * cy0)
                )
                H[b, r, c] = t
        for c in range(3):
            H[b, 0, c] = H[b, 0, c] / s1 + cx1 * H[b, 2, c]
            H[b, 1, c] = H[b, 1, c] / s1 + cy1 * H[b, 2, c]
        for r in range(3):
            for c in range(3):
                fro += H[b, r, c] * H[b, r, c]
        fro = math.sqrt(fro)
        h33 = H[b, 2, 2]
        scale = h33 if abs(h33) > 1e-8 * fro else max(fro, 1e-300)
        for r in range(3):
            for c in range(3):
                H[b, r, c] /= scale
        ok[b] = True
    return H, ok


@numba.njit(cache=True, error_model="numpy")
def dlt_normal_equations(
    p0: np.ndarray, p1: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """AᵀA (B, 9, 9) of the normalised DLT of (B, N, 2) point pairs where valid (B, N) is True
    (both points finite), and the Hartley transforms T0, T1 (B, 3, 3) of each side:
    ``homography.fit_homographies``, without forming A."""
    nb, n = p0.shape[0], p0.shape[1]
    ata = np.zeros((nb, 9, 9))
    t0, t1 = np.zeros((nb, 3, 3)), np.zeros((nb, 3, 3))
    x0, y0, x1, y1 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    r1, r2 = np.empty(9), np.empty(9)
    # a row pair's zeros add exact zeros (to sums that are never -0): the block of rows 0-2 is
    # r2 r2, of rows 3-5 r1 r1 (the same products: that block repeats the first), of 0-2 x 3-5
    # zero, and only the last three columns take both rows
    for b in range(nb):
        k = 0  # the valid pairs, gathered in order
        for i in range(n):
            if valid[b, i]:
                x0[k], y0[k], x1[k], y1[k] = p0[b, i, 0], p0[b, i, 1], p1[b, i, 0], p1[b, i, 1]
                k += 1
        cx0, cy0, s0 = _frame(x0[:k], y0[:k])
        cx1, cy1, s1 = _frame(x1[:k], y1[:k])
        for t, cx, cy, s in ((t0, cx0, cy0, s0), (t1, cx1, cy1, s1)):
            t[b, 0, 0] = t[b, 1, 1] = s
            t[b, 0, 2], t[b, 1, 2], t[b, 2, 2] = -s * cx, -s * cy, 1.0
        a = ata[b]
        for i in range(k):
            u, v = s0 * x0[i] - s0 * cx0, s0 * y0[i] - s0 * cy0
            x, y = s1 * x1[i] - s1 * cx1, s1 * y1[i] - s1 * cy1
            r1[0], r1[1], r1[2], r1[3], r1[4], r1[5] = 0.0, 0.0, 0.0, -u, -v, -1.0
            r1[6], r1[7], r1[8] = y * u, y * v, y
            r2[0], r2[1], r2[2], r2[3], r2[4], r2[5] = u, v, 1.0, 0.0, 0.0, 0.0
            r2[6], r2[7], r2[8] = -x * u, -x * v, -x
            for j in range(3):
                for q in range(j, 3):
                    a[j, q] += r2[j] * r2[q]
                for q in range(6, 9):
                    a[j, q] += r2[j] * r2[q]
                    a[j + 3, q] += r1[j + 3] * r1[q]
            for j in range(6, 9):
                for q in range(j, 9):
                    a[j, q] += r1[j] * r1[q] + r2[j] * r2[q]
        for j in range(3):
            for q in range(j, 3):
                a[j + 3, q + 3] = a[j, q]
        for j in range(9):
            for q in range(j):
                a[j, q] = a[q, j]
    return ata, t0, t1
