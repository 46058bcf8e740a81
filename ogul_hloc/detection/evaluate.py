"""Detection evaluation: VOC-style AP50 and recall50 on axis-aligned boxes or on quads."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from ..geometry.quads import quad_iou
from .labelme import is_night

Detections = tuple[np.ndarray, np.ndarray]  # (boxes or quads, scores)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU (N,M) of xyxy boxes a (N,4) and b (M,4)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def match_image(
    pred: np.ndarray,
    scores: np.ndarray,
    gt: np.ndarray,
    iou_thr: float = 0.5,
    iou_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] = box_iou,
) -> np.ndarray:
    """VOC matching in one image: tp flag (N,) for each prediction (original order).

    Predictions are visited by decreasing score; each one is assigned to its highest-IoU GT;
    it is a true positive if that IoU >= iou_thr and the GT is not taken yet.
    """
    n = len(scores)
    tp = np.zeros(n, bool)
    if n == 0 or len(gt) == 0:
        return tp
    iou = iou_fn(pred, gt)
    order = np.argsort(-np.asarray(scores), kind="stable")
    best = iou.argmax(1)
    best_iou = iou[np.arange(n), best]
    taken = np.zeros(len(gt), bool)
    for i in order[best_iou[order] >= iou_thr]:
        if not taken[best[i]]:
            taken[best[i]] = True
            tp[i] = True
    return tp


def average_precision(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    """All-point interpolated VOC AP from tp flags and scores pooled over a whole set."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    t = np.asarray(tp, bool)[order]
    ctp = np.cumsum(t)
    cfp = np.cumsum(~t)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def evaluate_detections(
    preds: dict[str, Detections],
    gts: dict[str, np.ndarray],
    score_threshold: float = 0.0,
    iou_thr: float = 0.5,
    iou_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] = box_iou,
) -> dict:
    """AP50 over all detections (ranked over the set) and recall50 / precision50 over those with
    score >= score_threshold; per-image gt/tp/fp at the threshold. Works on boxes or quads."""
    all_tp, all_sc, per_image = [], [], {}
    n_gt = 0
    n_tp_all = 0
    for name, gt in gts.items():
        boxes, scores = preds.get(name, (np.zeros((0, 4), np.float32), np.zeros(0, np.float32)))
        scores = np.asarray(scores, np.float64).reshape(-1)
        tp = match_image(boxes, scores, gt, iou_thr, iou_fn)
        # recall at the threshold: re-match only the kept detections (greedy order unchanged)
        keep = scores >= score_threshold
        tp_k = match_image(np.asarray(boxes)[keep], scores[keep], gt, iou_thr, iou_fn)
        all_tp.append(tp)
        all_sc.append(scores)
        n_gt += len(gt)
        n_tp_all += int(tp.sum())
        per_image[name] = {"gt": int(len(gt)), "tp": int(tp_k.sum()), "fp": int((~tp_k).sum())}
    tp = np.concatenate(all_tp) if all_tp else np.zeros(0, bool)
    sc = np.concatenate(all_sc) if all_sc else np.zeros(0)
    n_tp = sum(v["tp"] for v in per_image.values())
    n_det = sum(v["tp"] + v["fp"] for v in per_image.values())
    return {
        "ap50": average_precision(tp, sc, n_gt),
        "recall50": n_tp / n_gt if n_gt else float("nan"),
        "precision50": n_tp / n_det if n_det else float("nan"),
        "recall_all": n_tp_all / n_gt if n_gt else float("nan"),
        "n_gt": n_gt,
        "n_det": n_det,
        "score_threshold": float(score_threshold),
        "per_image": per_image,
    }


def evaluate_quads(
    preds: dict[str, Detections],
    gts: dict[str, np.ndarray],
    score_threshold: float = 0.0,
    iou_thr: float = 0.5,
) -> dict:
    """`evaluate_detections` on quads (M,4,2) with polygon IoU (e.g. the synthetic city's GT)."""
    return evaluate_detections(
        preds, gts, score_threshold, iou_thr, iou_fn=partial(quad_iou, any_order=True)
    )


def choose_threshold(
    preds: dict[str, Detections],
    gts: dict[str, np.ndarray],
    beta: float = 2.0,
    iou_thr: float = 0.5,
    min_threshold: float = 0.02,
) -> float:
    """Score threshold maximising F_beta at IoU iou_thr over the set (beta > 1 favours recall)."""
    tps, scs, n_gt = [], [], 0
    for name, gt in gts.items():
        boxes, scores = preds.get(name, (np.zeros((0, 4)), np.zeros(0)))
        tps.append(match_image(boxes, np.asarray(scores), gt, iou_thr))
        scs.append(np.asarray(scores, np.float64).reshape(-1))
        n_gt += len(gt)
    sc = np.concatenate(scs) if scs else np.zeros(0)
    if len(sc) == 0 or n_gt == 0:
        return float(min_threshold)
    tp = np.concatenate(tps)
    order = np.argsort(-sc, kind="stable")
    sc, tp = sc[order], tp[order]
    ctp = np.cumsum(tp)
    prec = ctp / np.arange(1, len(tp) + 1)
    rec = ctp / n_gt
    b2 = beta * beta
    f = (1 + b2) * prec * rec / np.maximum(b2 * prec + rec, 1e-12)
    # only cut where the next score differs (a threshold keeps all equal scores)
    last = np.r_[sc[1:] != sc[:-1], True]
    f = np.where(last, f, -1)
    i = int(np.argmax(f))
    return float(max(sc[i], min_threshold))


def split_labelme_day_night(names: list[str]) -> dict[str, list[str]]:
    """Split names into LabelMeFacade night (`barcelona_spain_night`) and day lists."""
    return {
        "day": [n for n in names if not is_night(n)],
        "night": [n for n in names if is_night(n)],
    }
