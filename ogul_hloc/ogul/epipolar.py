"""The epipolar-checked fallback of a pair without a kept homography (issue 24).

NN-ratio matches (mutual, ratio 0.8) are few and precise, mutual NN matches many and dirty.
``epipolar_fallback`` fits a fundamental matrix to the NN-ratio matches (OpenCV USAC MAGSAC,
a fixed random state) and, where enough of them agree with it, returns every NN-ratio match
plus the mutual NN matches within ``px`` (Sampson distance) of it. A planar pair gives a
degenerate F, still consistent with the plane's matches, which is all a filter needs.
``consistent_with_fit`` is the same check for any two match sets (OGuL's additional NN
matches against the kept NN and verified guided ones, ``additional_epipolar_px``).
"""

from __future__ import annotations

import numpy as np

from .. import logger
from ..utils.geometry import fit_fundamental_usac, usac_params

USAC_ITERATIONS = 2000  # a modest cap: the NN-ratio matches are mostly inliers
USAC_CONFIDENCE = 0.999
USAC_STATE = 0  # USAC's fixed random state (cv2.setRNGSeed does not reach it)


def sampson_distance(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(N,) first-order geometric (Sampson) distance in px of the pairs p0 -> p1 under F."""
    x0 = np.concatenate([p0, np.ones((len(p0), 1))], 1)
    x1 = np.concatenate([p1, np.ones((len(p1), 1))], 1)
    Fx0 = x0 @ F.T  # epipolar lines in image 1
    Ftx1 = x1 @ F  # epipolar lines in image 0
    num = np.einsum("ij,ij->i", x1, Fx0) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.sqrt(num / den)
    return np.nan_to_num(d, nan=np.inf, posinf=np.inf)


def fit_fundamental(p0: np.ndarray, p1: np.ndarray, px: float) -> np.ndarray | None:
    """F fitted to p0 -> p1 by USAC MAGSAC at threshold ``px``; None when fewer than 8 pairs
    or when OpenCV fails on them (degenerate input raises ``cv2.error``)."""
    params = usac_params(
        USAC_STATE, threshold=float(px), confidence=USAC_CONFIDENCE, maxIterations=USAC_ITERATIONS
    )
    F, why = fit_fundamental_usac(p0, p1, params)
    if F is None and len(p0) >= 8 and why != "no F":
        logger.debug(f"epipolar fallback: no F ({why})")
    return F


def consistent_with_fit(
    kp0: np.ndarray,
    kp1: np.ndarray,
    fit_m0: np.ndarray,
    test_m0: np.ndarray,
    px: float,
    min_inliers: int,
) -> np.ndarray | None:
    """(N0,) True where ``test_m0`` is a match within ``px`` (Sampson) of the F fitted to the
    matches ``fit_m0`` (matches0, -1: none); None when that F has fewer than ``min_inliers``
    inliers among them (or cannot be fitted)."""
    idx = np.nonzero(fit_m0 >= 0)[0]
    if len(idx) < max(int(min_inliers), 8):
        return None
    p0, p1 = kp0[idx], kp1[fit_m0[idx]]
    F = fit_fundamental(p0, p1, px)
    if F is None or int((sampson_distance(F, p0, p1) < px).sum()) < min_inliers:
        return None
    ok = np.zeros(len(test_m0), bool)
    rows = np.nonzero(test_m0 >= 0)[0]
    if len(rows):
        ok[rows] = sampson_distance(F, kp0[rows], kp1[test_m0[rows]]) < px
    return ok


def epipolar_fallback(
    kp0: np.ndarray,
    kp1: np.ndarray,
    ratio_nn: np.ndarray,
    mutual_nn: np.ndarray,
    px: float,
    min_inliers: int,
) -> np.ndarray | None:
    """matches0 (N0,): every NN-ratio match ``ratio_nn`` plus each mutual NN match
    ``mutual_nn`` within ``px`` of the F fitted to the NN-ratio matches; None (the caller's
    other fallback) when that F has fewer than ``min_inliers`` inliers among them."""
    extra = np.where(ratio_nn < 0, mutual_nn, -1)
    ok = consistent_with_fit(kp0, kp1, ratio_nn, extra, px, min_inliers)
    if ok is None:
        return None
    out = np.asarray(ratio_nn, np.int64).copy()
    out[ok] = mutual_nn[ok]
    return out
