"""Do door and sign anchors rank the right homography first where windows alone tie?

On generated facades (``synth.facade_pair.make_anchor_pair``: a window grid with a door and a
shop sign, two partial views, missed boxes, distractors), each pair is judged twice, with its
boxes' classes and with every box a window: the census of all box-pair homographies
(``wxbs_diagnose.hypothesis_census``, GT = facade points) gives the rank of the best right one
by support, and ``match_boxes`` its first homography (right: median transfer error of the GT
points < r_search). ``anchor_census(n)`` returns the per-pair ranks and the counts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm import tqdm

from ..ogul.homography import project
from ..ogul.object_matching import match_boxes
from ..synth.facade_pair import make_anchor_pair
from .wxbs_diagnose import hypothesis_census

VARIANTS = ("windows", "classes")


def _first_right(objects0: dict, objects1: dict, corrs: np.ndarray, r: float) -> bool:
    """Whether box matching's first homography maps the GT points within r px (median)."""
    res = match_boxes(objects0, objects1)
    if len(res) == 0:
        return False
    err = np.linalg.norm(project(res.homographies[0], corrs[:, :2])[0] - corrs[:, 2:], axis=1)
    return bool(np.median(err) < r)


def anchor_census(
    n_pairs: int = 200, seed: int = 0, corner_noise: float = 1.0, conf: dict | None = None
) -> dict[str, Any]:
    """Ranks of the right homography with and without classes on n generated pairs (box
    corners noised by ``corner_noise`` px; 0 isolates the grid's ties from corner error)."""
    from ..matchers.ogul import OGuL

    conf = {**OGuL().conf, **(conf or {})}
    pairs = []
    for i in tqdm(range(n_pairs), desc="anchor census", leave=False):
        s = make_anchor_pair(seed + i, corner_noise=corner_noise)
        p0 = s["facade_pts0"]
        corrs = np.c_[p0, project(s["H"], p0)[0]]
        entry: dict[str, Any] = {"seed": seed + i}
        for v in VARIANTS:
            o0, o1 = s["objects0"], s["objects1"]
            if v == "windows":
                o0, o1 = {**o0, "box_class": None}, {**o1, "box_class": None}
            c = hypothesis_census(o0, o1, corrs, conf)
            entry[v] = {
                "rank_by_support": c.get("rank_by_support"),
                "first_right": _first_right(o0, o1, corrs, float(conf["r_search"])),
            }
        pairs.append(entry)
    return {"pairs": pairs, "counts": _counts(pairs)}


def _counts(pairs: list[dict]) -> dict[str, int]:
    """Pairs with a right supported homography, ranked first, tied or beaten, per variant."""
    out: dict[str, int] = {"pairs": len(pairs)}
    for v in VARIANTS:
        ranks = [p[v]["rank_by_support"] for p in pairs]
        out[f"{v}_right_supported"] = sum(r is not None for r in ranks)
        out[f"{v}_ranked_first"] = sum(r == 1 for r in ranks)
        out[f"{v}_match_first_right"] = sum(p[v]["first_right"] for p in pairs)
    w = [p["windows"]["rank_by_support"] for p in pairs]
    c = [p["classes"]["rank_by_support"] for p in pairs]
    out["fixed_by_classes"] = sum(a is not None and a > 1 and b == 1 for a, b in zip(w, c))
    out["broken_by_classes"] = sum(a == 1 and b != 1 for a, b in zip(w, c))
    return out
