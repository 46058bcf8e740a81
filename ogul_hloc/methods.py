"""Named methods, one table for the demo and the WxBS benchmark: each is a pipeline conf.

A method is a dict of ``pipeline.run`` keys: ``features`` and ``matcher`` (preset names or
``{"preset": NAME, ...overrides}``) and, for OGuL, ``objects``. OGuL methods leave the object
preset to the caller (``method_conf(name, objects=...)``): the demo uses weight-free box
descriptors (``windownet-raw``), the WxBS benchmark ALIKED GeM (``windownet-aliked``).
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

BASE_OBJECTS = "<objects>"  # placeholder for the caller's object preset
NN_RATIO = {"ratio_threshold": 0.8, "distance_threshold": None, "do_mutual_check": True}


def _ogul(objects: str = BASE_OBJECTS, **conf: Any) -> dict[str, Any]:
    return {"features": "sift", "matcher": "ogul", "objects": objects, **conf}


def _matcher_ablation(tag: str, **model: Any) -> dict[str, Any]:
    """sift+ogul with matcher-conf overrides (same object store)."""
    matcher = {"preset": "ogul", "output": f"matches-ogul-{tag}", "model": model}
    return _ogul(matcher=matcher)


def _box_ablation(*sources: str) -> dict[str, Any]:
    """sift+ogul with only the given box sources (its own object store, tagged)."""
    tag = "".join(sources)
    return _ogul({"preset": BASE_OBJECTS, "tag": tag, "geometry": {"sources": list(sources)}})


METHODS: dict[str, dict[str, Any]] = {
    "sift+nn-mutual": {"features": "sift", "matcher": "NN-mutual"},
    "sift+nn-ratio": {"features": "sift", "matcher": "NN-ratio"},
    "sift+adalam": {"features": "sift", "matcher": "adalam"},
    "sift+ogul": _ogul(),
    "aliked+nn-mutual": {"features": "aliked-n16", "matcher": "NN-mutual"},
    "aliked+ogul": _ogul(features="aliked-n16", matcher="ogul-aliked"),
    # ablations (paper tables 2-4, and the additions beyond the paper)
    "sift+ogul-O": _box_ablation("O"),
    "sift+ogul-OA": _box_ablation("OA"),
    "sift+ogul-R": _box_ablation("R"),
    "sift+ogul-RA": _box_ablation("RA"),
    "sift+ogul-VP": _matcher_ablation("VP", vp_constraint=True),
    "sift+ogul-noadd": _matcher_ablation("noadd", additional_matches=False),
    "sift+ogul-nocheck": _matcher_ablation("nocheck", nn_check=False),
    "sift+ogul-refine": _matcher_ablation("refine", refine_guided=True),
    # without a homography: plain mutual NN (no ratio test), as before the fallback rule
    "sift+ogul-mutualfb": _matcher_ablation("mutualfb", fallback_ratio_threshold=None),
    # the paper's order: no appearance check, guided matches first, NN only on the rest
    "sift+ogul-paper": _matcher_ablation("paper", nn_check=False, keep_confident_nn=False),
    # safety rules (issue 24): no verified homography -> exactly NN-ratio (s1); and only verified
    # homographies add matches, the other added matches pass NN-ratio's ratio test (s2)
    "sift+ogul-s1": _matcher_ablation("s1", nn_below_evidence=True, fallback_ratio_threshold=0.8),
    "sift+ogul-s2": _matcher_ablation(
        "s2", unverified="drop", fallback_ratio_threshold=0.8, nn=NN_RATIO
    ),
    # no verified homography -> exactly the fallback NN (mutual, ratio 0.95)
    "sift+ogul-s4": _matcher_ablation("s4", nn_below_evidence=True),
    # an unverified homography adds matches only at evidence z >= 2 (verified: 2.5); a pair
    # with none left: exactly the fallback NN
    "sift+ogul-s5": _matcher_ablation("s5", evidence_level=2.0),
    "sift+ogul-s3": _matcher_ablation("s3", unverified="drop", fallback_ratio_threshold=0.8),
    # issue 24, session 2026-12-23b: guided matches kept within 1.5 px of a homography
    # refitted on them (ogul.safety.refit_guided): "refit" drops the far ones whatever the
    # refit's support, "refit50" only where at least half lie within 1.5 px of it; mfb: the
    # mutual NN fallback, f98: fallback ratio 0.98
    "sift+ogul-refit": _matcher_ablation("refit", guided_refit_px=1.5, refit_min_fraction=0.0),
    "sift+ogul-refit-mfb": _matcher_ablation(
        "refit-mfb", guided_refit_px=1.5, fallback_ratio_threshold=None, refit_min_fraction=0.0
    ),
    "sift+ogul-refit-f98": _matcher_ablation(
        "refit-f98", guided_refit_px=1.5, fallback_ratio_threshold=0.98, refit_min_fraction=0.0
    ),
    "sift+ogul-refit50": _matcher_ablation("refit50", guided_refit_px=1.5, refit_min_fraction=0.5),
    "sift+ogul-refit50-mfb": _matcher_ablation(
        "refit50-mfb", guided_refit_px=1.5, fallback_ratio_threshold=None, refit_min_fraction=0.5
    ),
    "aliked+ogul-refit": _ogul(
        features="aliked-n16",
        matcher={
            "preset": "ogul-aliked",
            "output": "matches-ogul-aliked-refit",
            "model": {"guided_refit_px": 1.5, "refit_min_fraction": 0.5},
        },
    ),
    # the appearance veto checked against every mutual NN match (nn_check_ratio None), the
    # matches the ALIKED conf keeps, instead of the ratio-0.8 ones (mcheck: as the ogul-aliked
    # conf now does; rcheck: against the ratio-0.8 ones, the conf before 2026-12-23b)
    "aliked+ogul-rcheck": _ogul(
        features="aliked-n16",
        matcher={
            "preset": "ogul-aliked",
            "output": "matches-ogul-aliked-rcheck",
            "model": {"nn_check_ratio": 0.8},
        },
    ),
    "aliked+ogul-mcheck": _ogul(
        features="aliked-n16",
        matcher={
            "preset": "ogul-aliked",
            "output": "matches-ogul-aliked-mcheck",
            "model": {"nn_check_ratio": None},
        },
    ),
    # as mcheck, the veto only with at least 30 mutual NN matches in the support (a night
    # support holds a dozen, mostly wrong, mutual NN matches; 12: the ratio check's minimum)
    "aliked+ogul-mcheck30": _ogul(
        features="aliked-n16",
        matcher={
            "preset": "ogul-aliked",
            "output": "matches-ogul-aliked-mcheck30",
            "model": {"nn_check_ratio": None, "nn_check_min_matches": 30},
        },
    ),
    "aliked+ogul-s2": _ogul(
        features="aliked-n16",
        matcher={
            "preset": "ogul-aliked",
            "output": "matches-ogul-aliked-s2",
            "model": {"nn": NN_RATIO},
        },
    ),
    # box detectors and descriptors
    "sift+ogul-mser": _ogul("mser-raw"),
    "sift+ogul-rawdesc": _ogul("windownet-raw"),
    "sift+ogul-aliked-desc": _ogul("windownet-aliked"),
    "sift+ogul-avgpool": _ogul("windownet-aliked-avg"),
}


def method_conf(name: str, objects: str = "windownet-aliked") -> dict[str, Any]:
    """The pipeline conf of a named method, with ``objects`` as the OGuL object preset."""
    if name not in METHODS:
        raise KeyError(f"Unknown method '{name}'; choose from {sorted(METHODS)}")
    conf = deepcopy(METHODS[name])
    obj = conf.get("objects")
    if obj == BASE_OBJECTS:
        conf["objects"] = objects
    elif isinstance(obj, dict):  # an ablation of the caller's object preset
        tag = obj.pop("tag")
        obj["preset"] = objects
        obj["output"] = f"objects-{objects}-{tag}"
    return conf
