"""OGuL's conf: one grouped default conf, the flat spelling of its keys, and their mapping.

``default_conf`` is the conf of ``match_ogul``, grouped by stage. Every key of a group may also
be given flat (``{"nn_check": False}`` is ``{"veto": {"nn_check": False}}``): ``FLAT_KEYS`` maps
each flat key to its group, and ``resolve_conf`` accepts either spelling (a key that is neither
is an error naming it). ``flat_conf`` gives a conf back in the flat spelling, the one the hloc
adapter (``matchers/ogul.py``) stores and the stages (``ogul.guided``, ``ogul.verify``, ...)
read; the NN keys of the ``nn`` group stay under ``nn`` there, as in hloc's NN matcher conf.
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

default_conf: dict[str, Any] = {
    "device": None,  # where the descriptor similarity runs (None: CUDA when available)
    "boxes": {  # box matching: candidate homographies between facade planes (Sec. 3.2)
        "K": 5,  # candidate boxes of image 1 per box of image 0 (box-descriptor cosine)
        "iou_threshold": 0.5,  # IoU of a projected and a detected box to support a homography
        "min_support": 2,  # box pairs (the generating one included) a homography needs
        "vp_constraint": False,  # refit on the boxes with the plane's VP pairs (paper's refit)
        "vp_weight": 4.0,  # weight of one VP relative to one box corner in that refit
        "vp_max_angle": 10.0,  # a VP pair is used if the box-only fit predicts it within (deg)
        "max_homographies": 20,  # stop after that many homographies
        "lo_iterations": 3,  # local optimisation: refits of the best hypotheses on their support
        "lo_candidates": 10,  # hypotheses refitted per round (largest refined support wins)
        "max_projections": 5000,  # box projections scored at once (beyond: preemptive scoring)
        # choose each homography among the LO candidates by evidence (True), or by support
        # with the evidence breaking its ties ("ties")
        "rank_by_evidence": False,
    },
    "homography": {  # degenerate-homography limits, for box matching and every refit
        "max_scale": 8.0,  # linear scale on the support within [1/max_scale, max_scale]
        "max_condition": 50.0,  # condition number in the Hartley frames of support and image
    },
    "verification": {  # each homography scored against its own shifted projections
        "verify": True,  # off: every homography is verified
        "verify_min_score": 2.5,  # z-score (feature + image evidence) a verified one needs
        # the z a homography of only min_support box pairs needs (None: verify_min_score)
        "verify_min_score_minimal": 3.6,
        "verify_null_shifts": 12,  # shifts (2-4 r_search, all directions) making the null
        "verify_image_scale": 0.5,  # image evidence (orientation fields) at this fraction of size
        "verify_max_keypoints": 150,  # most support keypoints of the feature evidence (strided)
        "unverified": "add",  # an unverified one "add"s matches to NN-free features, or "drop"s
        "nn_below_evidence": False,  # no verified homography: the pair gets the fallback NN
        "evidence_level": None,  # an unverified one below this z adds nothing (None: all add)
    },
    "veto": {  # appearance check: drop a homography the confident NN matches contradict
        "nn_check": True,  # on / off
        "nn_check_ratio": 0.8,  # ratio test of those confident (mutual) NN matches
        "nn_check_min_matches": 12,  # confident NN matches in the support needed to judge
        "nn_check_min_fraction": 0.3,  # vetoed when fewer of them agree with the homography
        "nn_check_radius": 20.0,  # agreement: |H(p0) - p1| below this (px)
        # in box matching: a vetoed homography frees its boxes for the next one
        "veto_in_greedy": False,
    },
    "refinement": {  # verified homographies aligned on the images (needs images)
        "refine": "ecc",  # "ecc" (direct alignment, ours), "opencv-ecc" (OpenCV's) or None
        "ecc_iterations": 50,  # ECC iterations at the evidence scale
        "ecc_eps": 1e-4,  # ECC convergence (parameter change)
        "ecc_blur": 3,  # Gaussian pre-filter of ECC's images (odd size, px)
        "ecc_max_pixels": 100000,  # larger supports are aligned on crops downscaled to this
        "grow_refined": 0.5,  # a refined support grows by this fraction of sqrt(hull area)
        # (lo, hi): a refined homography's radius narrows from r_search_refined at ECC's final
        # correlation <= lo to refined_radius_min at >= hi (None: r_search_refined for all)
        "refined_radius_rho": None,
        "refined_radius_min": 2.0,
    },
    "guided": {  # homography-guided matching within each homography's support (Sec. 3.4)
        "r_search": 10.0,  # search radius (px) around a feature's projection
        "r_search_refined": 5.0,  # the radius around a refined homography's projection
        "guided_ratio_threshold": None,  # ratio test among the in-radius candidates (None: off)
        # the match, projected back by H^-1, must find the same feature among the support's
        # (on since 2026-12-25: near misses of a right homography mostly fail it)
        "guided_mutual": True,
        "guided_distance_weight": 0.0,  # rank by similarity - w (d / r_search)^2 (0: the paper)
        "max_candidates": 32,  # most candidates per feature (nearest first)
        "support_margin": 0.25,  # support: box hull dilated by this x sqrt(hull area) ...
        "support_margin_px": 10.0,  # ... plus this many px
        "refine_guided": False,  # refit each homography on its guided matches, match again
        "refine_threshold": 4.0,  # that refit's USAC MAGSAC threshold (px)
        "refine_min_matches": 12,  # guided matches it needs
        "refine_min_inliers": 10,  # inliers it needs to be accepted
        "refine_max_shift": 2.0,  # support corners may move by less than this x r_search
        "refine_significance": 3.0,  # inliers over what uniform matches on the disc would give
        "guided_refit_px": None,  # keep guided matches within this many px of a homography
        # refitted on its own guided matches (ogul.safety; None: off, measured and not kept)
        "refit_min_matches": 8,  # a homography with fewer guided matches near it keeps them all
        "refit_min_fraction": 0.5,  # ... and so does one with fewer than this share near the refit
    },
    "nn": {  # nearest-neighbour matching around the guided matches, and the fallback
        "ratio_threshold": None,  # ratio test of the NN matches
        "distance_threshold": None,  # descriptor distance limit of the NN matches
        "do_mutual_check": True,  # mutual NN matches only
        "additional_matches": True,  # NN matches among the features not guided-matched
        "fallback_nn": True,  # a pair with no homography gets plain NN matches
        "fallback_ratio_threshold": 0.95,  # their ratio test (None: ratio_threshold)
        # epipolar-checked fallback (ogul.epipolar; None: off, the ratio fallback alone): the
        # mutual NN matches within this many px (Sampson) of an F fitted to the NN-ratio ones
        "fallback_epipolar_px": 3.0,
        "fallback_epipolar_min_inliers": 12,  # F's inliers needed (else the fallback above)
        "fallback_epipolar_ratio": 0.8,  # the ratio test of those NN-ratio (mutual) matches
        # True: the ratio fallback's matches (fallback_ratio_threshold) plus the F-consistent
        # mutual NN ones; False: the NN-ratio matches plus those
        "fallback_epipolar_union": True,
        "fallback_epipolar_else_mutual": True,  # union: too few F inliers gives mutual NN
        # with a kept homography: additional NN matches kept only within this many px of an F
        # fitted to the kept NN and verified guided matches (None: off; min_inliers as above)
        "additional_epipolar_px": None,
        # with a kept homography: NN matches among the features still unmatched after the kept
        # NN and guided ones (False: none; the kept NN matches and the fallback stay)
        "remaining_nn": True,
        "keep_confident_nn": True,  # confident NN matches kept before guided ones (False: paper)
        "keep_mutual_nn": False,  # every mutual NN match kept before guided ones (ALIKED)
        # every mutual NN match in a kept homography's support kept before guided ones where at
        # least this share of them agree with it (None: only the agreeing ones)
        "keep_mutual_nn_above": None,
    },
}

GROUPS = tuple(k for k, v in default_conf.items() if isinstance(v, dict))
# the flat spelling: each group key -> its group (the NN keys also nest under "nn")
FLAT_KEYS: dict[str, str] = {k: g for g in GROUPS for k in default_conf[g]}
# keys of the ``nn`` group that the flat spelling keeps under ``nn`` (hloc's NN matcher conf)
NN_MATCHER_KEYS = ("ratio_threshold", "distance_threshold", "do_mutual_check")


def resolve_conf(conf: dict | None = None, defaults: dict | None = None) -> dict[str, Any]:
    """The full grouped conf of ``conf`` (grouped, flat or mixed) over ``defaults``.

    ``defaults`` (default ``default_conf``) may hold more top-level keys (the hloc adapter's
    ``objects``, ``images``); any other key is a ``ValueError`` naming it.
    """
    out = deepcopy(default_conf if defaults is None else defaults)
    for key, value in (conf or {}).items():
        if key in GROUPS and isinstance(value, dict):
            for k, v in value.items():
                if k not in out[key]:
                    raise ValueError(f"OGuL conf: unknown key {key}.{k!r}")
                out[key][k] = deepcopy(v)
        elif key in FLAT_KEYS:
            out[FLAT_KEYS[key]][key] = deepcopy(value)
        elif key in out and key not in GROUPS:
            out[key] = deepcopy(value)
        else:
            raise ValueError(f"OGuL conf: unknown key {key!r}")
    return out


def flat_conf(conf: dict | None = None, defaults: dict | None = None) -> dict[str, Any]:
    """The full conf in the flat spelling: group keys at the top, NN matcher keys in ``nn``."""
    grouped = resolve_conf(conf, defaults)
    out = {k: v for k, v in grouped.items() if k not in GROUPS}
    for g in GROUPS:
        out.update({k: v for k, v in grouped[g].items() if g != "nn" or k not in NN_MATCHER_KEYS})
    out["nn"] = {k: grouped["nn"][k] for k in NN_MATCHER_KEYS}
    return out


def stage_defaults(*groups: str) -> dict[str, Any]:
    """The flat defaults of some groups (a stage's own defaults, e.g. box matching's)."""
    return {k: v for g in groups for k, v in deepcopy(default_conf[g]).items()}
