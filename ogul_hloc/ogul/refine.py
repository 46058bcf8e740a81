"""Pixel-precise refinement of verified box homographies from image evidence.

A box homography is fitted on detector corners (a few pixels of noise each). Here it is refined
by direct alignment: ECC (``ecc_align``, inverse compositional) maximises the correlation of
the two supports' contrast-normalised gradient magnitudes (invariant to the contrast reversals
of day against night) over a full homography, starting from the box fit. The result is kept
only when the evidence improves (``accept_refinement``) and it moves the support by less than
``refine_max_shift``·r_search; guided matching then searches within ``r_search_refined`` of its
projections, or (``refined_radius_rho``) within a radius that narrows as ECC's final correlation
rises: on the synthetic city a refined H is 0.3 px off at a correlation above 0.6, 0.9 px at
0.25-0.4 and 3.6 px below 0.25.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import logger
from .conf import stage_defaults
from .homography import homography_ok, project, translation
from .verify import ImageEvidence, contrast_weight, orientation_scores, zero_shift_score
from .verify_kernels import centred_gather, ecc_jacobian

# refinement's defaults (keys documented in ``ogul.conf.default_conf``)
REFINE_DEFAULTS = stage_defaults("refinement")
# guided matching then searches within ``r_search_refined`` (GUIDED_DEFAULTS) of a refined H


def refined_radius(rho: float | None, conf: dict) -> float:
    """A refined homography's search radius: ``r_search_refined``, or with ``refined_radius_rho``
    (lo, hi), linear in ECC's final correlation rho from it at rho <= lo down to
    ``refined_radius_min`` at rho >= hi."""
    r = float(conf["r_search_refined"])
    band = conf["refined_radius_rho"]
    if band is None or rho is None or not np.isfinite(rho):
        return r
    lo, hi = (float(b) for b in band)
    t = float(np.clip((rho - lo) / max(hi - lo, 1e-9), 0.0, 1.0))
    return r + t * (min(float(conf["refined_radius_min"]), r) - r)


def _crop(lo: np.ndarray, hi: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Integer crop [lo, hi] clipped to an image of shape (h, w)."""
    lo = np.maximum(np.floor(lo).astype(int), 0)
    hi = np.minimum(np.ceil(hi).astype(int), [shape[1] - 1, shape[0] - 1])
    return lo, hi


_DX = np.array([[-0.5, 0.0, 0.5]], np.float32)  # the central difference of the gradients


def ecc_align(
    template: np.ndarray,
    image: np.ndarray,
    mask: np.ndarray,
    W: np.ndarray,
    iterations: int = 50,
    eps: float = 1e-4,
    blur: int = 3,
    stats: dict | None = None,
) -> np.ndarray | None:
    """W (3, 3; template px to image px) refined by inverse-compositional ECC; None on divergence.

    It maximises the enhanced correlation coefficient (Evangelidis and Psarakis, 2008) between
    the template and the image warped by W, over the template pixels that W maps into ``mask``
    at the start. The template's Jacobian and Hessian are computed once, so an iteration is one
    warp and nine dot products. It stops when the correlation changes by less than ``eps``.
    A ``stats`` dict receives ``rho``, the last correlation.
    """
    th, tw = template.shape
    T, I = np.asarray(template, np.float32), np.asarray(image, np.float32)
    if blur:
        T, I = cv2.GaussianBlur(T, (blur, blur), 0, 0), cv2.GaussianBlur(I, (blur, blur), 0, 0)
    W = np.asarray(W, np.float64) / W[2, 2]
    inverse = cv2.WARP_INVERSE_MAP
    dom = cv2.warpPerspective(mask.astype(np.uint8), W, (tw, th), flags=cv2.INTER_NEAREST | inverse)
    dom[[0, -1], :], dom[:, [0, -1]] = 0, 0  # no gradient on the template's border
    idx = np.flatnonzero(dom)
    if len(idx) < 256:
        return None
    gx, gy = cv2.filter2D(T, -1, _DX).ravel(), cv2.filter2D(T, -1, _DX.T).ravel()
    # the warp's parameters act on coordinates centred on the template, of unit half-size
    L, c = 0.5 * max(th, tw), np.array([(tw - 1) / 2, (th - 1) / 2])
    G = ecc_jacobian(gx, gy, idx, tw, c[0], c[1], L)  # the zero-mean template's Jacobian
    ir = centred_gather(T.ravel(), idx, np.empty(len(idx), np.float32))
    try:
        Hinv = np.linalg.inv((G @ G.T).astype(np.float64))
    except np.linalg.LinAlgError:
        return None
    Gr = (G @ ir).astype(np.float64)
    ir2 = float(ir @ ir)
    if not ir2 > 0:  # a flat template: nothing to correlate
        return None
    HGr = Hinv @ Gr
    lam_n = ir2 - Gr @ HGr
    N = np.array([[1 / L, 0, -c[0] / L], [0, 1 / L, -c[1] / L], [0, 0, 1.0]])
    N_inv = np.linalg.inv(N)
    warped, iw = np.empty((th, tw), np.float32), np.empty(len(idx), np.float32)
    rho = -1.0
    for it in range(iterations):
        cv2.warpPerspective(
            I, W, (tw, th), dst=warped, flags=cv2.INTER_LINEAR | inverse,
            borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        centred_gather(warped.ravel(), idx, iw)
        iw2, corr = float(iw @ iw), float(ir @ iw)
        if not iw2 > 0:
            return None
        last, rho = rho, corr / np.sqrt(iw2 * ir2)
        if it and abs(rho - last) < eps:
            break
        Gw = (G @ iw).astype(np.float64)
        lam_d = corr - Gw @ HGr
        if not lam_d > 0:  # the step would lower the correlation
            return None
        dp = Hinv @ ((lam_n / lam_d) * Gw - Gr)
        D = np.array([[1 + dp[0], dp[1], dp[2]], [dp[3], 1 + dp[4], dp[5]], [dp[6], dp[7], 1.0]])
        try:  # the template moved by D: the image warp composes with its inverse
            W = W @ (N_inv @ np.linalg.inv(D) @ N)
        except np.linalg.LinAlgError:
            return None
        W /= W[2, 2]
        if not np.isfinite(W).all():
            return None
    if stats is not None:
        stats["rho"] = float(rho)
    return W


def _ecc(template: np.ndarray, image: np.ndarray, W: np.ndarray, mask: np.ndarray,
         conf: dict, stats: dict | None = None) -> np.ndarray | None:  # fmt: skip
    """``ecc_align`` with the conf's iterations, eps and blur."""
    return ecc_align(
        template, image, mask, W, conf["ecc_iterations"], conf["ecc_eps"], conf["ecc_blur"], stats
    )


def _opencv_ecc(template: np.ndarray, image: np.ndarray, W: np.ndarray, mask: np.ndarray,
                conf: dict, stats: dict | None = None) -> np.ndarray | None:  # fmt: skip
    """``ecc_align``'s W by OpenCV's forward-additive ECC (``stats``: its ``rho``); None when it
    fails."""
    crit = (
        cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
        conf["ecc_iterations"],
        conf["ecc_eps"],
    )
    try:
        rho, W = cv2.findTransformECC(
            np.ascontiguousarray(template), np.ascontiguousarray(image),
            (W / W[2, 2]).astype(np.float32), cv2.MOTION_HOMOGRAPHY, crit, mask,
            int(conf["ecc_blur"]),
        )  # fmt: skip
    except cv2.error as e:
        logger.debug(f"ECC refinement failed: {e}")
        return None
    if not np.isfinite(W).all():
        return None
    if stats is not None:
        stats["rho"] = float(rho)
    return W.astype(np.float64)


# the aligners of the conf key ``refine``: (template, image, W, mask, conf, stats) -> W or None
ALIGNERS = {"ecc": _ecc, "opencv-ecc": _opencv_ecc}


def ecc_refine(
    ev0: ImageEvidence,
    ev1: ImageEvidence,
    H: np.ndarray,
    poly0: np.ndarray,
    conf: dict,
    stats: dict | None = None,
) -> np.ndarray | None:
    """H refined by ECC on the contrast-normalised gradient magnitudes of the support poly0
    (image 0) and its image under H (image 1), at full resolution on crops of the two
    supports; None when ECC fails or the support leaves image 1 (``stats``: the aligner's)."""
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
    template, image = contrast_weight(crop1), contrast_weight(crop0)
    # the mask marks the valid pixels of the input image (image 0): its support
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillPoly(mask, [np.round((poly0 - lo0) * s).astype(np.int32)], 1)
    if mask.sum() < 256:
        return None
    # ECC's warp maps template pixels to input pixels: the inverse of H between the crops
    W = S @ translation(-lo0) @ np.linalg.inv(H) @ translation(lo1) @ np.linalg.inv(S)
    W = ALIGNERS[conf["refine"]](template, image, W, mask, conf, stats)
    if W is None:
        return None
    W = np.linalg.inv(S) @ W @ S
    H_new = translation(lo1) @ np.linalg.inv(W) @ translation(-lo0)
    return H_new / H_new[2, 2] if abs(H_new[2, 2]) > 1e-12 else None


def refine_homography(
    ev0: ImageEvidence | None,
    ev1: ImageEvidence | None,
    H: np.ndarray,
    poly0: np.ndarray,
    conf: dict,
    stats: dict | None = None,
) -> tuple[np.ndarray, bool]:
    """(H refined, True) when the refinement is accepted, else (H, False); ``stats`` receives
    the aligner's final correlation ``rho``."""
    if conf.get("refine") not in ALIGNERS or ev0 is None or ev1 is None:
        return H, False
    H_new = ecc_refine(ev0, ev1, H, poly0, conf, stats)
    if H_new is None:
        return H, False
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    if not homography_ok(H_new[None], np.asarray(poly0, np.float64)[None], **lim)[0]:
        return H, False
    a, _ = project(H, poly0)
    b, _ = project(H_new, poly0)
    if np.linalg.norm(a - b, axis=1).max() > conf["refine_max_shift"] * conf["r_search"]:
        return H, False
    before = zero_shift_score(ev0, ev1, H, poly0)  # (verification's, when it scored H)
    after = orientation_scores(ev0, ev1, H_new, poly0, np.zeros((1, 2)))[0]
    if not (np.isfinite(after) and after > before):
        return H, False
    return H_new, True
