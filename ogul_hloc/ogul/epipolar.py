"""The epipolar-checked fallback of a pair without a kept homography (issue 24).

NN-ratio matches (mutual, ratio 0.8) are few and precise, mutual NN matches many and dirty.
``epipolar_fallback`` fits a fundamental matrix to the NN-ratio matches (OpenCV USAC MAGSAC,
a fixed random state) and, where enough of them agree with it, returns every NN-ratio match
plus the mutual NN matches within ``px`` (Sampson distance) of it. A planar pair gives a
degenerate F, still consistent with the plane's matches, which is all a filter needs.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import logger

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
    if len(p0) < 8:
        return None
    p = cv2.UsacParams()
    p.score = cv2.SCORE_METHOD_MAGSAC
    p.loMethod = cv2.LOCAL_OPTIM_SIGMA
    p.threshold = float(px)
    p.confidence = USAC_CONFIDENCE
    p.maxIterations = USAC_ITERATIONS
    p.randomGeneratorState = USAC_STATE
    try:
        F, _ = cv2.findFundamentalMat(
            np.ascontiguousarray(p0, np.float64), np.ascontiguousarray(p1, np.float64), p
        )
    except cv2.error as err:
        logger.debug(f"epipolar fallback: no F ({str(err).strip().splitlines()[-1]})")
        return None
    if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
        return None
    return F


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
    idx = np.nonzero(ratio_nn >= 0)[0]
    if len(idx) < max(int(min_inliers), 8):
        return None
    p0, p1 = kp0[idx], kp1[ratio_nn[idx]]
    F = fit_fundamental(p0, p1, px)
    if F is None or int((sampson_distance(F, p0, p1) < px).sum()) < min_inliers:
        return None
    out = np.asarray(ratio_nn, np.int64).copy()
    add = np.nonzero((mutual_nn >= 0) & (out < 0))[0]
    if len(add):
        ok = sampson_distance(F, kp0[add], kp1[mutual_nn[add]]) < px
        out[add[ok]] = mutual_nn[add[ok]]
    return out
