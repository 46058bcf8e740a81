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
    """Hartley frame of points: centroid (cx, cy) and scale s (mean distance -> sqrt(2))."""
    n = len(x)
    cx = cy = d = 0.0
    for i in range(n):
        cx += x[i]
        cy += y[i]
    cx, cy = cx / n, cy / n
    for i in range(n):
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
