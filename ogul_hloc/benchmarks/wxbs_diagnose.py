"""How right is each box homography? (``ogul benchmark wxbs --diagnose``)

For every candidate homography of an OGuL pair (kept, vetoed or rejected), the hand-marked GT
correspondences inside its support (the hull of its image-0 boxes, dilated as guided matching
dilates it) give: their count, the median transfer error |H(x0) - x1| in px of the box
homography and of the final (refined) one, and correct = median error < r_search.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..geometry.quads import is_valid_quad
from ..ogul.guided import convex_hull, in_support
from ..ogul.homography import fit_homography, transfer_errors
from ..ogul.object_matching import (
    anchor_classes,
    box_classes,
    greedy_one_to_one,
    plausible_hypotheses,
    score_hypotheses,
)
from ..ogul.verify import STATUS_NAMES
from ..utils.classes import BOX_CLASSES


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
        e_box = transfer_errors(cand_H[h], p0, p1, front_only=True)
        e_fin = transfer_errors(final_H[h], p0, p1, front_only=True)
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


def _supported_sets(
    H: np.ndarray,
    q0: np.ndarray,
    q1: np.ndarray,
    conf: dict,
    chunk: int = 1000,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """One-to-one IoU support (box0 ids, box1 ids, summed IoU) of every homography H, in
    chunks of H (same-class box pairs only, with ``classes``)."""
    out = []
    for s in range(0, len(H), chunk):
        part = H[s : s + chunk]
        hyp, i0, i1, iou = score_hypotheses(part, q0, q1, conf["iou_threshold"], classes=classes)
        keep = greedy_one_to_one(hyp, i0, i1, iou, len(part), len(q0), len(q1))
        order = np.nonzero(keep)[0][np.argsort(hyp[keep], kind="stable")]
        hyp, i0, i1, iou = hyp[order], i0[order], i1[order], iou[order]
        cuts = np.searchsorted(hyp, np.arange(len(part) + 1))
        out += [(i0[a:b], i1[a:b], float(iou[a:b].sum())) for a, b in zip(cuts[:-1], cuts[1:])]
    return out


def _rank_of_best(key: np.ndarray, correct: np.ndarray) -> int | None:
    """1-based rank of the best-keyed correct entry, None if none; ties and the entries that
    could not be judged count against it."""
    if not correct.any():
        return None
    best = key[correct].max()
    return int((key[~correct] >= best).sum()) + 1


def hypothesis_census(
    objects0: dict,
    objects1: dict,
    corrs: np.ndarray,
    conf: dict,
    rank: Callable[[list[np.ndarray], list[np.ndarray]], np.ndarray] | None = None,
) -> dict[str, Any]:
    """Every box-pair homography of a pair judged on the GT inside its support (module doc).

    Each plausible hypothesis (valid quads of one class, ``homography_ok``) gets its one-to-one
    IoU support on all boxes, same-class pairs only; a supported one (``min_support`` pairs or
    more) is refitted on its boxes and judged as ``diagnose_pair`` judges a candidate (median
    transfer error of the GT inside the dilated hull of its image-0 boxes < r_search), a
    single-box one on its own box.
    ``rank(b0s, b1s)``, e.g. ``OGuL.evidence_ranker(data)``, adds the evidence scores of the
    supported ones. Returns counts, the largest support of a right and of a wrong one, and the
    rank of the best right one by support (then summed IoU, as box matching orders them) and
    by evidence.
    """
    q0 = np.asarray(objects0["boxes"], np.float64).reshape(-1, 4, 2)
    q1 = np.asarray(objects1["boxes"], np.float64).reshape(-1, 4, 2)
    corrs = np.asarray(corrs, np.float64).reshape(-1, 4)
    out: dict[str, Any] = {"boxes": [len(q0), len(q1)]}
    valid0, valid1 = is_valid_quad(q0), is_valid_quad(q1)
    q0, q1 = np.nan_to_num(q0), np.nan_to_num(q1)
    d = [np.zeros((0, len(q))) for q in (q0, q1)]  # no descriptors: K = M1 takes every pair
    cls = box_classes(objects0, objects1)  # as box matching: same-class pairs only
    conf_all = {**conf, "K": len(q1)}
    pairs, H = plausible_hypotheses(q0, q1, *d, valid0, valid1, conf_all, cls)
    ii = pairs[:, 0]
    out["plausible"] = int(len(H))
    sets = _supported_sets(H, q0, q1, conf, classes=cls)
    margin = (conf["support_margin"], conf["support_margin_px"])
    r = float(conf["r_search"])

    def judge(Hj: np.ndarray, b0: np.ndarray) -> float | None:
        inside = in_support(corrs[:, :2], convex_hull(q0[b0].reshape(-1, 2)), *margin)
        if not inside.any():
            return None
        return float(
            np.median(transfer_errors(Hj, corrs[inside, :2], corrs[inside, 2:], front_only=True))
        )

    single = correct_single = 0
    sup, iou_sum, err, b0s, b1s, anchors = [], [], [], [], [], []
    for h, (b0, b1, q) in enumerate(sets):
        if len(b0) < conf["min_support"]:
            single += 1
            e = judge(H[h], np.array([ii[h]]))
            correct_single += int(e is not None and e < r)
            continue
        Hf = fit_homography(q0[b0].reshape(-1, 2), q1[b1].reshape(-1, 2))
        e = judge(H[h] if Hf is None else Hf, b0)
        sup.append(len(b0))
        iou_sum.append(q)
        err.append(np.nan if e is None else e)
        b0s.append(b0)
        b1s.append(b1)
        anchors.append(int(anchor_classes(np.zeros(len(b0), np.int64), b0, cls, 1)[0]))
    err = np.array(err, np.float64)
    sup = np.array(sup, np.int64)
    right = np.nan_to_num(err, nan=np.inf) < r
    wrong = np.nan_to_num(err, nan=-np.inf) >= r
    # support first, then distinct anchor classes, summed IoU breaking ties (each < 1)
    frac = np.array(iou_sum) / (sup.max(initial=0) + 1.0)
    anchors = np.array(anchors, np.int64)
    if anchors.any():  # at most len(BOX_CLASSES) - 1 distinct anchor classes
        frac = (anchors + frac) / len(BOX_CLASSES)
    out.update(
        {
            "single_box": single,
            "single_box_correct": correct_single,
            "supported": int(len(sup)),
            "judged": int(np.isfinite(err).sum()),
            "correct": int(right.sum()),
            "max_support_correct": int(sup[right].max()) if right.any() else None,
            "max_support_wrong": int(sup[wrong].max()) if wrong.any() else None,
            "rank_by_support": _rank_of_best(sup + frac, right),
            "anchor_classes_correct": int(anchors[right].max()) if right.any() else None,
        }
    )
    if rank is not None:
        score = np.zeros(0)
        if len(sup):
            score = np.nan_to_num(np.asarray(rank(b0s, b1s), np.float64), nan=-np.inf)
        out["rank_by_evidence"] = _rank_of_best(score, right)
        out["best_evidence_correct"] = float(score[right].max()) if right.any() else None
        out["best_evidence_wrong"] = float(score[wrong].max()) if wrong.any() else None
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
        lines += census_lines(r["pairs"], night_pairs)
    return "\n".join(lines)


def census_lines(pairs: dict, night_pairs: set[str] | None = None) -> list[str]:
    """One line per pair with a ``"hypotheses"`` census: right / supported hypotheses, the
    largest support of a right and of a wrong one, the right one's rank by support / evidence."""
    lines = []
    for pid, p in sorted(
        pairs.items(), key=lambda x: (night_pairs is None or x[0] not in night_pairs, x[0])
    ):
        c = p.get("hypotheses")
        if not c:
            continue
        split = "" if night_pairs is None else ("night " if pid in night_pairs else "day   ")
        lines.append(
            f"  census {split}{pid}: boxes {c['boxes'][0]}x{c['boxes'][1]}, right "
            f"{c.get('correct', 0)} of {c.get('supported', 0)} supported (single boxes "
            f"{c.get('single_box_correct', 0)} of {c.get('single_box', 0)}), largest support "
            f"right {c.get('max_support_correct')} / wrong {c.get('max_support_wrong')}, "
            f"rank of the best right one by support {c.get('rank_by_support')}, by evidence "
            f"{c.get('rank_by_evidence')}"
        )
    return lines
