"""Pixel-precise refinement of verified box homographies from image evidence.

A box homography is fitted on detector corners (a few pixels of noise each). Here it is refined
by direct alignment: OpenCV's ECC maximises the correlation of the two supports' contrast-
normalised gradient magnitudes (invariant to the contrast reversals of day against night) over
a full homography, starting from the box fit. The result is kept only when the evidence improves
(``accept_refinement``) and it moves the support by less than ``refine_max_shift``·r_search;
guided matching then searches within ``r_search_refined`` of its projections.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import logger
from .conf import stage_defaults
from .homography import homography_ok, project, translation
from .verify import ImageEvidence, orientation_field, orientation_scores

# refinement's defaults (keys documented in ``ogul.conf.default_conf``)
REFINE_DEFAULTS = stage_defaults("refinement")
# guided matching then searches within ``r_search_refined`` (GUIDED_DEFAULTS) of a refined H


def _crop(lo: np.ndarray, hi: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Integer crop [lo, hi] clipped to an image of shape (h, w)."""
    lo = np.maximum(np.floor(lo).astype(int), 0)
    hi = np.minimum(np.ceil(hi).astype(int), [shape[1] - 1, shape[0] - 1])
    return lo, hi


def ecc_refine(
    ev0: ImageEvidence, ev1: ImageEvidence, H: np.ndarray, poly0: np.ndarray, conf: dict
) -> np.ndarray | None:
    """H refined by ECC on the contrast-normalised gradient magnitudes of the support poly0
    (image 0) and its image under H (image 1), at full resolution on crops of the two
    supports; None when ECC fails or the support leaves image 1."""
    poly0 = np.asarray(poly0, np.float64)
    H = np.asarray(H, np.float64)
    q, w = project(H, poly0)
    if not (w > 0).all() or not np.isfinite(q).all():
        return None
    lo1, hi1 = _crop(q.min(0), q.max(0), ev1.full.shape)
    lo0, hi0 = _crop(poly0.min(0) - 8, poly0.max(0) + 8, ev0.full.shape)
    if (hi1 - lo1 < 16).any() or (hi0 - lo0 < 16).any():
        return None
    crop1 = ev1.full[lo1[1] : hi1[1] + 1, lo1[0] : hi1[0] + 1].astype(np.float32)
    crop0 = ev0.full[lo0[1] : hi0[1] + 1, lo0[0] : hi0[0] + 1].astype(np.float32)
    s = min(1.0, float(np.sqrt(conf["ecc_max_pixels"] / max(crop1.size, crop0.size, 1))))
    S = np.diag([s, s, 1.0])
    if s < 1.0:
        crop1 = cv2.resize(crop1, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        crop0 = cv2.resize(crop0, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    template, image = np.abs(orientation_field(crop1)), np.abs(orientation_field(crop0))
    # the mask marks the valid pixels of the input image (image 0): its support
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillPoly(mask, [np.round((poly0 - lo0) * s).astype(np.int32)], 1)
    if mask.sum() < 256:
        return None
    # ECC's warp maps template pixels to input pixels: the inverse of H between the crops
    W = S @ translation(-lo0) @ np.linalg.inv(H) @ translation(lo1) @ np.linalg.inv(S)
    W = (W / W[2, 2]).astype(np.float32)
    crit = (
        cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
        conf["ecc_iterations"],
        conf["ecc_eps"],
    )
    try:
        _, W = cv2.findTransformECC(
            np.ascontiguousarray(template),
            np.ascontiguousarray(image),
            W,
            cv2.MOTION_HOMOGRAPHY,
            crit,
            mask,
            int(conf["ecc_blur"]),
        )
    except cv2.error as e:
        logger.debug(f"ECC refinement failed: {e}")
        return None
    if not np.isfinite(W).all():
        return None
    W = np.linalg.inv(S) @ W.astype(np.float64) @ S
    H_new = translation(lo1) @ np.linalg.inv(W) @ translation(-lo0)
    return H_new / H_new[2, 2] if abs(H_new[2, 2]) > 1e-12 else None


def refine_homography(
    ev0: ImageEvidence | None,
    ev1: ImageEvidence | None,
    H: np.ndarray,
    poly0: np.ndarray,
    conf: dict,
) -> tuple[np.ndarray, bool]:
    """(H refined, True) when the refinement is accepted, else (H, False)."""
    if conf.get("refine") != "ecc" or ev0 is None or ev1 is None:
        return H, False
    H_new = ecc_refine(ev0, ev1, H, poly0, conf)
    if H_new is None:
        return H, False
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    if not homography_ok(H_new[None], np.asarray(poly0, np.float64)[None], **lim)[0]:
        return H, False
    a, _ = project(H, poly0)
    b, _ = project(H_new, poly0)
    if np.linalg.norm(a - b, axis=1).max() > conf["refine_max_shift"] * conf["r_search"]:
        return H, False
    zero = np.zeros((1, 2))
    before = orientation_scores(ev0, ev1, H, poly0, zero)[0]
    after = orientation_scores(ev0, ev1, H_new, poly0, zero)[0]
    if not (np.isfinite(after) and after > before):
        return H, False
    return H_new, True
