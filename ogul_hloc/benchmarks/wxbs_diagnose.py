"""How right is each box homography? (``ogul benchmark wxbs --diagnose``)

For every candidate homography of an OGuL pair (kept, vetoed or rejected), the hand-marked GT
correspondences inside its support (the hull of its image-0 boxes, dilated as guided matching
dilates it) give: their count, the median transfer error |H(x0) - x1| in px of the box
homography and of the final (refined) one, and correct = median error < r_search.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..ogul.guided import convex_hull, in_support
from ..ogul.homography import project
from ..ogul.verify import STATUS_NAMES


def transfer_errors(H: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """|H(p0) - p1| per point pair in px (inf where H sends a point to infinity or behind)."""
    if len(p0) == 0:
        return np.zeros(0)
    q, w = project(np.asarray(H, np.float64), np.asarray(p0, np.float64))
    err = np.linalg.norm(q - p1, axis=1)
    return np.where((w > 0) & np.isfinite(err), err, np.inf)


def support_hull(boxes0: np.ndarray, box_pairs: np.ndarray, h: int) -> np.ndarray:
    """Convex hull of the image-0 boxes that support candidate h."""
    b0 = box_pairs[box_pairs[:, 2] == h, 0]
    return convex_hull(np.asarray(boxes0, np.float64).reshape(-1, 4, 2)[b0].reshape(-1, 2))


def diagnose_pair(
    diag: dict[str, np.ndarray], boxes0: np.ndarray, corrs: np.ndarray, conf: dict
) -> list[dict[str, Any]]:
    """One entry per candidate homography of a pair (see the module docstring)."""
    out = []
    if "candidate_homographies" not in diag:
        return out
    cand_H = np.asarray(diag["candidate_homographies"]).reshape(-1, 3, 3)
    final_H = np.asarray(diag["candidate_final"]).reshape(-1, 3, 3)
    bp = np.asarray(diag["candidate_box_pairs"], np.int64).reshape(-1, 3)
    status = np.asarray(diag["candidate_status"]).reshape(-1)
    score = np.asarray(diag.get("homography_score", np.full(len(cand_H), np.nan))).reshape(-1)
    radius = np.asarray(diag.get("candidate_r_search", np.full(len(cand_H), np.nan))).reshape(-1)
    r_default = float(conf["r_search"])
    corrs = np.asarray(corrs, np.float64).reshape(-1, 4)
    for h in range(len(cand_H)):
        hull = support_hull(boxes0, bp, h)
        inside = in_support(corrs[:, :2], hull, conf["support_margin"], conf["support_margin_px"])
        p0, p1 = corrs[inside, :2], corrs[inside, 2:]
        e_box = transfer_errors(cand_H[h], p0, p1)
        e_fin = transfer_errors(final_H[h], p0, p1)
        r = float(radius[h]) if np.isfinite(radius[h]) else r_default
        n = int(inside.sum())
        med_box = float(np.median(e_box)) if n else None
        med = float(np.median(e_fin)) if n else None
        out.append(
            {
                "status": STATUS_NAMES.get(int(status[h]), str(int(status[h]))),
                "support": int((bp[:, 2] == h).sum()),
                "score": None if not np.isfinite(score[h]) else float(score[h]),
                "num_gt": n,
                "median_error_box": med_box,
                "median_error": med,
                "within_10px": float(np.mean(e_fin < 10)) if n else None,
                "r_search": r,
                "correct": None if med is None else bool(med < r_default),
                "correct_box": None if med_box is None else bool(med_box < r_default),
            }
        )
    return out


def summarize(result: dict, night_pairs: set[str] | None = None) -> str:
    """Correct / wrong counts per method and status, median errors before / after refinement."""
    lines = []
    for method, r in result["methods"].items():
        entries = [
            (pid, h) for pid, p in r["pairs"].items() for h in p.get("homographies", []) or []
        ]
        if not entries:
            continue
        lines.append(f"{method}: {len(entries)} candidate homographies")
        for split in ("night", "day"):
            sel = [
                h
                for pid, h in entries
                if night_pairs is None or ((pid in night_pairs) == (split == "night"))
            ]
            for st in STATUS_NAMES.values():
                hs = [h for h in sel if h["status"] == st]
                judged = [h for h in hs if h["correct"] is not None]
                if not hs:
                    continue
                ok = sum(h["correct"] for h in judged)
                ok_box = sum(h["correct_box"] for h in judged)
                good = [h for h in judged if h["correct"]]
                mb = np.median([h["median_error_box"] for h in good]) if good else float("nan")
                mf = np.median([h["median_error"] for h in good]) if good else float("nan")
                lines.append(
                    f"  {split:5s} {st:10s} {len(hs):3d} ({len(judged)} with GT): correct "
                    f"{ok} (box fit {ok_box}), wrong {len(judged) - ok}; median error of the "
                    f"correct ones {mb:.1f} px box fit -> {mf:.1f} px final"
                )
            if night_pairs is None:
                break
    return "\n".join(lines)
