"""Batched homography estimation (normalised DLT, optional vanishing-point rows) and checks."""

from __future__ import annotations

import numpy as np

from .conf import default_conf
from .homography_kernels import dlt_normal_equations, homographies_ok, quad_homographies

LIMITS = default_conf["homography"]  # max_scale, max_condition


def to_homogeneous(pts: np.ndarray) -> np.ndarray:
    """Append a column of ones to (..., 2) points."""
    return np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], -1)


def project(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map (..., N, 2) points by (..., 3, 3) homographies; returns xy (..., N, 2) and w (..., N)."""
    x = to_homogeneous(np.asarray(pts, np.float64)) @ np.swapaxes(H, -1, -2)
    w = x[..., 2]
    safe = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return x[..., :2] / safe[..., None], w


def transfer_errors(
    H: np.ndarray, p0: np.ndarray, p1: np.ndarray, front_only: bool = False
) -> np.ndarray:
    """|H(p0) - p1| in px per point pair (N,); with ``front_only``, inf where H sends a point
    to infinity or behind (w <= 0)."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    if len(p0) == 0:
        return np.zeros(0)
    q, w = project(np.asarray(H, np.float64), p0)
    err = np.linalg.norm(q - np.asarray(p1, np.float64), axis=1)
    bad = ~np.isfinite(err) | (w <= 0) if front_only else ~np.isfinite(err)
    return np.where(bad, np.inf, err)


def translation(d: np.ndarray) -> np.ndarray:
    """The 3x3 homography of the translation by d (2,)."""
    return np.array([[1.0, 0, d[0]], [0, 1.0, d[1]], [0, 0, 1.0]])


def normalization_transform(pts: np.ndarray) -> np.ndarray:
    """(..., 3, 3) Hartley transforms: centroid to origin, mean distance sqrt(2)."""
    c = pts.mean(-2)
    dx, dy = pts[..., 0] - c[..., None, 0], pts[..., 1] - c[..., None, 1]
    dist = np.sqrt(dx * dx + dy * dy)  # = the norm over the last axis, on x and y arrays
    s = np.sqrt(2) / np.maximum(dist.mean(-1), 1e-12)
    T = np.zeros(pts.shape[:-2] + (3, 3))
    T[..., 0, 0] = s
    T[..., 1, 1] = s
    T[..., 0, 2] = -s * c[..., 0]
    T[..., 1, 2] = -s * c[..., 1]
    T[..., 2, 2] = 1.0
    return T


def dlt_rows(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """(..., 2N, 9) DLT rows of homogeneous correspondences x1 ~ H x0 given as (..., N, 3)."""
    a, b, c = x1[..., 0:1], x1[..., 1:2], x1[..., 2:3]
    # per correspondence the rows [0, -c x0, b x0] and [c x0, 0, -a x0]
    rows = np.zeros(x0.shape[:-1] + (2, 9), np.result_type(x0, x1))
    rows[..., 0, 3:6] = -c * x0
    rows[..., 0, 6:9] = b * x0
    rows[..., 1, 0:3] = c * x0
    rows[..., 1, 6:9] = -a * x0
    return rows.reshape(x0.shape[:-2] + (-1, 9))


def _solve(A: np.ndarray) -> np.ndarray:
    """Least-squares null vectors (..., 9) of (..., R, 9) systems."""
    _, v = np.linalg.eigh(np.swapaxes(A, -1, -2) @ A)  # eigenvalues ascending
    return v[..., :, 0]


def homography_from_quads(q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homographies (B,3,3) mapping the corners of (B,4,2) quads q0 onto q1, and ok (B,)
    (compiled: ``homography_kernels.quad_homographies``; the identity where not ok)."""
    q0 = np.ascontiguousarray(q0, np.float64).reshape(-1, 4, 2)
    q1 = np.ascontiguousarray(q1, np.float64).reshape(-1, 4, 2)
    return quad_homographies(q0, q1)


def _scale(H: np.ndarray) -> np.ndarray:
    """Scale that makes H[2,2] = 1 where possible, else the Frobenius norm (sign kept)."""
    h33 = H[..., 2, 2]
    fro = np.linalg.norm(H.reshape(H.shape[:-2] + (9,)), axis=-1)
    return np.where(np.abs(h33) > 1e-8 * fro, h33, np.maximum(fro, 1e-300))


def fit_homography(
    p0: np.ndarray,
    p1: np.ndarray,
    weights: np.ndarray | None = None,
    vp0: np.ndarray | None = None,
    vp1: np.ndarray | None = None,
    vp_weight: float = 1.0,
) -> np.ndarray | None:
    """Weighted normalised DLT on (N,2) point pairs plus optional (V,3) homogeneous VP pairs.

    VP pairs are constraints v1 ~ H v0 on homogeneous points (finite or at infinity); each gets
    weight ``vp_weight`` relative to a point correspondence. Returns None when degenerate.
    """
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    finite = np.isfinite(p0) & np.isfinite(p1)
    ok = finite[:, 0] & finite[:, 1]
    p0, p1 = p0[ok], p1[ok]
    if len(p0) < 4:
        return None
    wts = np.ones(len(p0)) if weights is None else np.asarray(weights, np.float64)[ok]
    T0, T1 = normalization_transform(p0), normalization_transform(p1)
    x0 = to_homogeneous(p0) @ T0.T
    x1 = to_homogeneous(p1) @ T1.T
    A = dlt_rows(x0[None], x1[None])[0]
    if weights is not None:  # (unweighted: a product by 1, which changes nothing)
        A = A * np.repeat(wts, 2)[:, None]
    if vp0 is not None and vp1 is not None and len(vp0):
        v0 = np.asarray(vp0, np.float64).reshape(-1, 3) @ T0.T
        v1 = np.asarray(vp1, np.float64).reshape(-1, 3) @ T1.T
        v0 /= np.maximum(np.linalg.norm(v0, axis=1, keepdims=True), 1e-300)
        v1 /= np.maximum(np.linalg.norm(v1, axis=1, keepdims=True), 1e-300)
        good = np.isfinite(v0).all(1) & np.isfinite(v1).all(1)
        if good.any():
            Av = dlt_rows(v0[good][None], v1[good][None])[0] * vp_weight
            A = np.concatenate([A, Av], 0)
    h = _solve(A)
    if not np.isfinite(h).all():
        return None
    H = np.linalg.inv(T1) @ h.reshape(3, 3) @ T0
    return H / _scale(H)


def fit_homographies(
    p0: np.ndarray, p1: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched unweighted normalised DLT: (B,N,2) point pairs where mask (B,N) is True.

    Returns (B,3,3) homographies and ok (B,): at least 4 finite pairs and a finite solution.
    The normal equations are compiled (``homography_kernels.dlt_normal_equations``).
    """
    p0 = np.ascontiguousarray(p0, np.float64)
    p1 = np.ascontiguousarray(p1, np.float64)
    finite = np.isfinite(p0) & np.isfinite(p1)  # (an x & y of views: .all(-1) is slower)
    m = np.asarray(mask, bool) & finite[..., 0] & finite[..., 1]
    ata, T0, T1 = dlt_normal_equations(p0, p1, m)
    _, v = np.linalg.eigh(ata)  # eigenvalues ascending: the null vector first
    H = np.linalg.inv(T1) @ v[..., :, 0].reshape(-1, 3, 3) @ T0
    H = H / _scale(H)[:, None, None]
    finite = np.isfinite(H).all((1, 2))
    ok = (m.sum(1) >= 4) & finite
    return (H if finite.all() else np.nan_to_num(H)), ok


def homography_ok(
    H: np.ndarray,
    pts0: np.ndarray,
    max_scale: float = LIMITS["max_scale"],
    max_condition: float = LIMITS["max_condition"],
) -> np.ndarray:
    """(B,) sanity of (B,3,3) homographies over their (B,N,2) image-0 support points.

    Rejects: the line at infinity crossing the support (w changes sign), orientation flips
    (det J <= 0, i.e. corner order reversed), linear scale outside [1/max_scale, max_scale],
    and a normalised condition number above max_condition (compiled:
    ``homography_kernels.homographies_ok``).
    """
    H = np.ascontiguousarray(H, np.float64).reshape(-1, 3, 3)
    pts0 = np.asarray(pts0, np.float64)
    if pts0.ndim == 2:
        pts0 = np.broadcast_to(pts0, (len(H),) + pts0.shape)
    if len(H) == 0:
        return np.zeros(0, bool)
    pts0 = np.ascontiguousarray(pts0)
    return homographies_ok(H, pts0, float(max_scale), float(max_condition))


def corner_error(H_est: np.ndarray, H_true: np.ndarray, pts: np.ndarray) -> float:
    """Mean distance between the projections of (N,2) points by two homographies."""
    a, _ = project(H_est, pts)
    b, _ = project(H_true, pts)
    return float(np.linalg.norm(a - b, axis=-1).mean())
