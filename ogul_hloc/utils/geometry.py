"""Small geometry helpers: relative poses, fundamental matrices, epipolar errors."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pycolmap


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix of a 3-vector."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def calibration_matrix(camera: pycolmap.Camera) -> np.ndarray:
    """3×3 intrinsics in hloc's pixel convention (principal point minus 0.5)."""
    K = np.asarray(camera.calibration_matrix(), dtype=float).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def relative_pose(
    cam0_from_world: pycolmap.Rigid3d, cam1_from_world: pycolmap.Rigid3d
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of camera 1 from camera 0."""
    T0 = np.eye(4)
    T0[:3] = cam0_from_world.matrix()
    T1 = np.eye(4)
    T1[:3] = cam1_from_world.matrix()
    T = T1 @ np.linalg.inv(T0)
    return T[:3, :3], T[:3, 3]


def fundamental_from_poses(
    K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """F with x1ᵀ F x0 = 0 for the relative pose (R, t) of camera 1 from camera 0."""
    E = skew(t) @ R
    return np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)


def max_epipolar_distance(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Max of the two point-to-epipolar-line distances (px), vectorized over N matches."""
    if len(p0) == 0:
        return np.zeros(0)
    h0 = np.concatenate([p0, np.ones((len(p0), 1))], 1)
    h1 = np.concatenate([p1, np.ones((len(p1), 1))], 1)
    l1 = h0 @ F.T  # lines in image 1
    l0 = h1 @ F  # lines in image 0
    num = np.abs(np.sum(h1 * l1, axis=1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0, d1)


def rotation_translation_error(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray
) -> tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two world-to-camera poses."""
    c_est = -R_est.T @ t_est
    c_gt = -R_gt.T @ t_gt
    dt = float(np.linalg.norm(c_est - c_gt))
    cos = (np.trace(R_est @ R_gt.T) - 1) / 2
    dr = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return dt, dr


def usac_params(state: int = 0, **settings: Any) -> cv2.UsacParams:
    """OpenCV USAC settings (MAGSAC score, sigma LO, 0.25 px, 0.999, 100000 iterations) at one
    random state (``cv2.setRNGSeed`` does not reach the USAC flags); ``settings`` override
    ``cv2.UsacParams`` attributes by name."""
    p = cv2.UsacParams()
    p.score = cv2.SCORE_METHOD_MAGSAC
    p.loMethod = cv2.LOCAL_OPTIM_SIGMA
    p.threshold = 0.25
    p.confidence = 0.999
    p.maxIterations = 100000
    p.randomGeneratorState = int(state)
    for name, value in settings.items():
        setattr(p, name, value)
    return p


def fit_fundamental_usac(
    p0: np.ndarray, p1: np.ndarray, params: cv2.UsacParams
) -> tuple[np.ndarray | None, str | None]:
    """(F, None) fitted to p0 -> p1 by USAC with ``params``; (None, why) with fewer than 8
    pairs, when OpenCV fails on them (degenerate input raises ``cv2.error``) or gives no F."""
    if len(p0) < 8:
        return None, f"{len(p0)} matches"
    try:
        F, _ = cv2.findFundamentalMat(
            np.ascontiguousarray(p0, np.float64), np.ascontiguousarray(p1, np.float64), params
        )
    except cv2.error as err:
        return None, str(err).strip().splitlines()[-1]
    if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
        return None, "no F"
    return F, None
