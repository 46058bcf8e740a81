"""Object (box) matching: homography hypotheses from box pairs, IoU support, greedy selection."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .. import logger
from ..geometry.quads import is_valid_quad
from ..utils.classes import WINDOW
from .box_index import BoxIndex
from .box_kernels import greedy_pairs, score_pairs, top_k_rows
from .conf import stage_defaults
from .homography import (
    fit_homographies,
    fit_homography,
    homography_from_quads,
    homography_ok,
    project,
)

# box matching's defaults (keys documented in ``ogul.conf.default_conf``)
BOX_MATCH_DEFAULTS = stage_defaults("boxes", "homography")


@dataclass
class BoxMatches:
    """Result of object matching: kept homographies and their supporting box pairs."""

    homographies: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    hypotheses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    box_pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    support: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    vp_used: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))

    def __len__(self) -> int:
        return len(self.homographies)

    def boxes_of(self, h: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the image-0 and image-1 boxes supporting homography h."""
        sel = self.box_pairs[:, 2] == h
        return self.box_pairs[sel, 0], self.box_pairs[sel, 1]


def _normalize_desc(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, np.float64)
    d = d if np.isfinite(d).all() else np.nan_to_num(d)
    return d / np.maximum(np.linalg.norm(d, axis=0, keepdims=True), 1e-12)


def top_k_stable(sim: np.ndarray, k: int) -> np.ndarray:
    """Each row's k largest columns, largest first and the lower column first on ties: the
    same as ``np.argsort(-sim, axis=1, kind="stable")[:, :k]`` (compiled,
    ``box_kernels.top_k_rows``)."""
    return top_k_rows(np.ascontiguousarray(sim, np.float64), int(k))


def box_hypotheses(
    quads0: np.ndarray,
    quads1: np.ndarray,
    desc0: np.ndarray,
    desc1: np.ndarray,
    K: int,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hypotheses from each box of image 0 and its K most similar boxes of image 1 (cosine).

    ``classes`` (class0 (M0,), class1 (M1,)): only boxes of the same class pair (None: all).
    Returns pairs (B, 2) [box0, box1], homographies (B, 3, 3) and ok (B,).
    """
    m0, m1 = len(quads0), len(quads1)
    k = min(int(K), m1)
    if m0 == 0 or k == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3, 3)), np.zeros(0, bool)
    if desc0.shape[0] == desc1.shape[0] and desc0.shape[0] > 0:
        sim = _normalize_desc(desc0).T @ _normalize_desc(desc1)
    else:
        sim = np.zeros((m0, m1))
    same = None
    if classes is not None:
        same = np.asarray(classes[0])[:, None] == np.asarray(classes[1])[None]
        sim = np.where(same, sim, -np.inf)  # the K most similar boxes of the same class
    top = top_k_stable(sim, k)
    pairs = np.stack([np.repeat(np.arange(m0), k), top.reshape(-1)], 1)
    H, ok = homography_from_quads(quads0[pairs[:, 0]], quads1[pairs[:, 1]])
    if same is not None:
        ok &= same[pairs[:, 0], pairs[:, 1]]
    return pairs, H, ok


def greedy_one_to_one(
    hyp: np.ndarray, i0: np.ndarray, i1: np.ndarray, iou: np.ndarray, n_hyp: int, m0: int, m1: int
) -> np.ndarray:
    """Per hypothesis, one-to-one box pairs greedily by IoU (the earlier pair on ties); the
    same pairs as the iterated mutual best."""
    if len(hyp) == 0:
        return np.zeros(0, bool)
    order = np.argsort(-np.asarray(iou, np.float64), kind="stable")  # best first, ties: earlier
    h, a, b = (np.asarray(x, np.int64) for x in (hyp, i0, i1))
    return greedy_pairs(h, a, b, order, int(n_hyp), int(m0), int(m1))


def score_hypotheses(
    H: np.ndarray,
    quads0: np.ndarray,
    quads1: np.ndarray,
    iou_threshold: float,
    valid0: np.ndarray | None = None,
    valid1: np.ndarray | None = None,
    index1: BoxIndex | None = None,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All (hypothesis, box0, box1) pairs with IoU(H box0, box1) > threshold (compiled loop,
    ``box_kernels.score_pairs``).

    Each projected box is compared with the detected boxes under its centre and under its
    points halfway to the corners (a ``BoxIndex`` of quads1, built when not given, gives them
    and their bounds): a detected box more than half covered by the projection is among them,
    in practice.

    Returns flat arrays hyp, i0, i1, iou, by hypothesis, then box0, then box1. Projected boxes
    that are flipped, non-convex or cross the line at infinity cannot support; with
    ``classes`` (class0 (M0,), class1 (M1,)) a box supports only onto a box of its own class.
    """
    nh, m0 = len(H), len(quads0)
    empty = (np.zeros(0, np.int64),) * 3 + (np.zeros(0),)
    if nh == 0 or m0 == 0 or len(quads1) == 0:
        return empty
    valid0 = np.ones(m0, bool) if valid0 is None else np.asarray(valid0, bool)
    valid1 = np.ones(len(quads1), bool) if valid1 is None else np.asarray(valid1, bool)
    sel0 = np.nonzero(valid0)[0]
    if not valid1.any() or len(sel0) == 0:
        return empty
    q0 = np.ascontiguousarray(quads0, np.float64).reshape(-1, 4, 2)
    q1 = np.ascontiguousarray(quads1, np.float64).reshape(-1, 4, 2)
    index1 = BoxIndex(q1, valid1) if index1 is None else index1
    c0, c1 = (np.zeros(0, np.int64),) * 2 if classes is None else classes
    return score_pairs(
        np.ascontiguousarray(H, np.float64).reshape(-1, 3, 3),
        q0,
        sel0,
        q1,
        valid1,
        index1.bounds,
        index1.labels,
        np.asarray(index1.origin, np.float64),
        float(index1.cell),
        np.asarray(c0, np.int64),
        np.asarray(c1, np.int64),
        float(iou_threshold),
    )


class _LazyScores:
    """IoU pairs of the hypotheses, scored on all boxes on demand (``ensure``).

    Under ``max_projections`` every hypothesis is scored at once. Beyond, each is first scored
    on an evenly spread subset of the image-0 boxes; ``estimate`` ranks the unscored ones by
    their free subset support (plus their generating pair when it is not in the subset); once
    ranked, a hypothesis is scored on the other boxes only.
    """

    def __init__(
        self,
        H: np.ndarray,
        pairs: np.ndarray,
        q0: np.ndarray,
        q1: np.ndarray,
        valid0: np.ndarray,
        valid1: np.ndarray,
        conf: dict,
        index1: BoxIndex | None,
        classes: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.H, self.gen = H, pairs
        self.args = (q0, q1, conf["iou_threshold"])
        self.valid0, self.valid1, self.index1 = valid0, valid1, index1
        self.classes = classes
        nh, m0 = len(H), len(q0)
        self.budget = int(conf["max_projections"])
        self.scored = np.zeros(nh, bool)
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.sub, self.rest0 = None, valid0  # (rest0: the boxes a subset leaves unscored)
        if nh * m0 > self.budget and nh:
            ids = np.nonzero(valid0)[0]
            n_sub = int(np.clip(self.budget // nh, 8, len(ids)))
            sub = ids[np.linspace(0, len(ids) - 1, n_sub).round().astype(int)]
            mask = np.zeros(m0, bool)
            mask[sub] = True
            self.sub = score_hypotheses(
                H, q0, q1, self.args[2], mask, valid1, index1=index1, classes=classes
            )
            self.gen_outside = ~mask[pairs[:, 0]]
            self.rest0 = valid0 & ~mask
        else:
            self.ensure(np.arange(nh))

    def estimate(self, alive: np.ndarray, used0: np.ndarray, used1: np.ndarray) -> np.ndarray:
        """(nh,) subset support of the alive hypotheses among the free boxes."""
        hyp, i0, i1, _ = self.sub
        live = alive[hyp] & ~used0[i0] & ~used1[i1]
        est = np.bincount(hyp[live], minlength=len(self.H)).astype(np.float64)
        return np.where(alive, est + self.gen_outside, -1.0)

    def ensure(self, ids: np.ndarray) -> None:
        """Score the hypotheses ids on all boxes (once each): the subset's pairs, when there
        is one, and those of the other boxes, in the kernel's order (ids, box0, box1)."""
        ids = np.asarray(ids, np.int64)
        ids = ids[~self.scored[ids]]
        if len(ids) == 0:
            return
        q0, q1, thr = self.args
        hyp, i0, i1, iou = score_hypotheses(
            self.H[ids],
            q0,
            q1,
            thr,
            self.rest0,
            self.valid1,
            index1=self.index1,
            classes=self.classes,
        )
        if self.sub is not None:
            pos = np.full(len(self.H), -1)
            pos[ids] = np.arange(len(ids))
            at = pos[self.sub[0]]
            known = at >= 0
            hyp, i0, i1, iou = (
                np.concatenate([x, y[known]])
                for x, y in zip((hyp, i0, i1, iou), (at, *self.sub[1:]))
            )
            order = np.lexsort((i1, i0, hyp))
            hyp, i0, i1, iou = hyp[order], i0[order], i1[order], iou[order]
        self.parts.append((ids[hyp], i0, i1, iou))
        self.scored[ids] = True

    def pairs(self) -> tuple[np.ndarray, ...]:
        """hyp, i0, i1, iou of every hypothesis scored so far."""
        if len(self.parts) > 1:
            self.parts = [tuple(np.concatenate(x) for x in zip(*self.parts))]
        if not self.parts:
            return (np.zeros(0, np.int64),) * 3 + (np.zeros(0),)
        return self.parts[0]


def _vp_direction_angle(v_pred: np.ndarray, v_obs: np.ndarray, c: np.ndarray) -> float:
    """Angle (deg, modulo 180) between the directions from point c towards two homogeneous VPs."""
    d = []
    for v in (v_pred, v_obs):
        d.append(np.array([v[0] - v[2] * c[0], v[1] - v[2] * c[1]]))
    n = np.linalg.norm(d[0]) * np.linalg.norm(d[1])
    if not np.isfinite(n) or n < 1e-300:
        return 180.0
    cosang = abs(float(d[0] @ d[1])) / n
    return float(np.degrees(np.arccos(np.clip(cosang, 0, 1))))


def _vp_pairs(
    b0: np.ndarray, b1: np.ndarray, objects0: dict, objects1: dict
) -> tuple[np.ndarray, np.ndarray]:
    """The plane's (vertical, horizontal) VP pairs voted by the supporting box pairs."""
    vps0 = np.asarray(objects0.get("vps", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    vps1 = np.asarray(objects1.get("vps", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    bv0 = np.asarray(objects0.get("box_vps", np.zeros((0, 2))), np.int64).reshape(-1, 2)
    bv1 = np.asarray(objects1.get("box_vps", np.zeros((0, 2))), np.int64).reshape(-1, 2)
    out0, out1 = [], []
    if len(vps0) == 0 or len(vps1) == 0 or len(bv0) <= b0.max() or len(bv1) <= b1.max():
        return np.zeros((0, 3)), np.zeros((0, 3))
    for kind in range(2):
        a, b = bv0[b0, kind], bv1[b1, kind]
        good = (a >= 0) & (a < len(vps0)) & (b >= 0) & (b < len(vps1))
        if not good.any():
            continue
        pairs, counts = np.unique(np.stack([a[good], b[good]], 1), axis=0, return_counts=True)
        best = pairs[np.argmax(counts)]
        out0.append(vps0[best[0]])
        out1.append(vps1[best[1]])
    return np.array(out0).reshape(-1, 3), np.array(out1).reshape(-1, 3)


def refit_homography(
    H_init: np.ndarray,
    quads0: np.ndarray,
    quads1: np.ndarray,
    vp0: np.ndarray | None,
    vp1: np.ndarray | None,
    conf: dict,
) -> tuple[np.ndarray, bool]:
    """Refit on all supporting box corners (+ consistent VP pairs); returns (H, vp_used)."""
    p0, p1 = quads0.reshape(-1, 2), quads1.reshape(-1, 2)
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    H_box = fit_homography(p0, p1)
    if H_box is None or not homography_ok(H_box[None], p0[None], **lim)[0]:
        H_box = H_init
    if not conf["vp_constraint"] or vp0 is None or len(vp0) == 0:
        return H_box, False
    c0 = p0.mean(0)
    c1, _ = project(H_box, c0[None])
    keep = [
        _vp_direction_angle(H_box @ v0, v1, c1[0]) < conf["vp_max_angle"]
        for v0, v1 in zip(vp0, vp1)
    ]
    if not any(keep):
        return H_box, False
    keep = np.array(keep)
    H_vp = fit_homography(p0, p1, vp0=vp0[keep], vp1=vp1[keep], vp_weight=conf["vp_weight"])
    if H_vp is None or not homography_ok(H_vp[None], p0[None], **lim)[0]:
        return H_box, False
    return H_vp, True


def _local_optimization(
    cands: list[tuple[np.ndarray, np.ndarray, float]],
    q0: np.ndarray,
    q1: np.ndarray,
    free0: np.ndarray,
    free1: np.ndarray,
    conf: dict,
    index1: BoxIndex | None = None,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Per candidate (box0, box1, quality): refit on its support and re-score on the free boxes
    while the support grows. All candidates are scored together in one call per iteration."""
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    out = list(cands)
    active = list(range(len(out)))
    alias: dict[int, int] = {}  # a candidate with the same box pairs as an earlier one
    for _ in range(int(conf["lo_iterations"])):
        seen: dict[bytes, int] = {}
        sizes = Counter(len(out[c][0]) for c in active)
        for c in list(active):
            b0, b1 = out[c][0], out[c][1]
            if sizes[len(b0)] == 1:  # no other candidate has as many pairs: none is the same
                continue
            o = np.lexsort((b1, b0))
            key = b0[o].tobytes() + b1[o].tobytes()  # (as many pairs: the same split)
            if key in seen:
                alias[c] = seen[key]
                active.remove(c)
            else:
                seen[key] = c
        if not active:
            break
        # corners of each active candidate's support, padded by repeating its boxes in order
        # (np.resize's padding; box 0 for an empty support)
        lens = np.array([len(out[c][0]) for c in active], np.int64)
        n = int(lens.max())
        flat = np.arange(n)[None] % np.maximum(lens, 1)[:, None] + (np.cumsum(lens) - lens)[:, None]
        flat[lens == 0] = lens.sum()
        zero = [np.zeros(1, np.int64)]
        sel0 = np.concatenate([out[c][0] for c in active] + zero)[flat]
        sel1 = np.concatenate([out[c][1] for c in active] + zero)[flat]
        mask = np.repeat(np.arange(n)[None] < lens[:, None], 4, axis=1)
        pts0 = q0[sel0].reshape(len(active), -1, 2)
        H_fit, ok = fit_homographies(pts0, q1[sel1].reshape(len(active), -1, 2), mask)
        if ok.all():  # (no copies)
            ok &= homography_ok(H_fit, pts0, **lim)
        else:
            ok[ok] &= homography_ok(H_fit[ok], pts0[ok], **lim)
        ids = [c for c, good in zip(active, ok.tolist()) if good]
        if not ids:
            break
        fits = H_fit if len(ids) == len(ok) else H_fit[ok]
        hyp, i0, i1, iou = score_hypotheses(
            fits, q0, q1, conf["iou_threshold"], free0, free1, index1=index1, classes=classes
        )
        keep = greedy_one_to_one(hyp, i0, i1, iou, len(fits), len(q0), len(q1))
        i0, i1, iou = i0[keep], i1[keep], iou[keep]
        # the kept pairs are by hypothesis: each fit's support is one slice
        ends = np.cumsum(np.bincount(hyp[keep], minlength=len(fits))).tolist()
        active = []
        for h, c in enumerate(ids):
            s, e = ends[h - 1] if h else 0, ends[h]
            if e - s > len(out[c][0]):
                out[c] = (i0[s:e], i1[s:e], float(iou[s:e].sum()))
                active.append(c)
    for c in sorted(alias):  # representatives come first, so chains resolve in order
        out[c] = out[alias[c]]
    return out


def plausible_hypotheses(
    q0: np.ndarray,
    q1: np.ndarray,
    d0: np.ndarray,
    d1: np.ndarray,
    valid0: np.ndarray,
    valid1: np.ndarray,
    conf: dict,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Box-pair hypotheses of valid (same-class) boxes whose homography is plausible."""
    pairs, H, ok = box_hypotheses(q0, q1, d0, d1, conf["K"], classes)
    ok &= valid0[pairs[:, 0]] & valid1[pairs[:, 1]]
    lim = {"max_scale": conf["max_scale"], "max_condition": conf["max_condition"]}
    if ok.any():
        ok[ok] &= homography_ok(H[ok], q0[pairs[ok, 0]], **lim)
    return pairs[ok], H[ok]


def anchor_classes(
    hyp: np.ndarray, i0: np.ndarray, classes: tuple[np.ndarray, np.ndarray] | None, n: int
) -> np.ndarray:
    """Per hypothesis (n,), how many distinct non-window classes its box pairs (hyp, i0) match.

    Doors, signs and arches occur once on a facade: they break the tie between a window grid
    and the same grid shifted by one window, which windows alone cannot.
    """
    if classes is None or len(hyp) == 0:
        return np.zeros(n, np.int64)
    c = np.asarray(classes[0], np.int64)[i0]
    anchor = c != WINDOW
    if not anchor.any():
        return np.zeros(n, np.int64)
    hc = np.unique(np.asarray(hyp, np.int64)[anchor] * (int(c.max()) + 1) + c[anchor])
    return np.bincount(hc // (int(c.max()) + 1), minlength=n)


def _round_candidates(
    lazy: _LazyScores, alive_h: np.ndarray, used0: np.ndarray, used1: np.ndarray, conf: dict
) -> tuple[np.ndarray, np.ndarray, tuple]:
    """One greedy round: the top alive hypotheses by one-to-one support (then distinct anchor
    classes, then summed IoU), their kept IoU pairs.

    Returns (ranked hypotheses, kept pair indices, (hyp, i0, i1, iou)); none ranked when no
    hypothesis reaches ``min_support``.
    """
    n_lo, (nh, m0, m1) = conf["lo_candidates"], (len(alive_h), len(used0), len(used1))
    if lazy.sub is not None:  # the most promising alive hypotheses, on all boxes
        est = lazy.estimate(alive_h, used0, used1)
        n_full = max(4 * int(n_lo), lazy.budget // max(m0, 1))
        top = np.argsort(-est, kind="stable")[:n_full]
        lazy.ensure(top[est[top] >= max(conf["min_support"] - 1, 1)])
    hyp, i0, i1, iou = lazy.pairs()
    live = alive_h[hyp] & ~used0[i0] & ~used1[i1]
    idx = np.nonzero(live)[0]
    keep = idx[greedy_one_to_one(hyp[idx], i0[idx], i1[idx], iou[idx], nh, m0, m1)]
    support = np.bincount(hyp[keep], minlength=nh)
    quality = np.bincount(hyp[keep], weights=iou[keep], minlength=nh)
    support[~alive_h] = 0
    anchors = anchor_classes(hyp[keep], i0[keep], lazy.classes, nh)
    ranked = np.lexsort((-quality, -anchors, -support))[: max(1, int(n_lo))]
    ranked = ranked[support[ranked] >= conf["min_support"]]
    return ranked, keep, (hyp, i0, i1, iou)


def _best_of_round(
    ranked: np.ndarray,
    keep: np.ndarray,
    scored: tuple[np.ndarray, ...],
    q0: np.ndarray,
    q1: np.ndarray,
    free0: np.ndarray,
    free1: np.ndarray,
    conf: dict,
    index1: BoxIndex | None,
    rank: Callable[[list[np.ndarray], list[np.ndarray]], np.ndarray] | None,
    classes: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[int, tuple[np.ndarray, np.ndarray]]:
    """The winning hypothesis of a greedy round and its box pairs after local optimisation.

    The top hypotheses are locally optimised; the largest refined support wins (a facade grid
    shifted by one window scores almost as well as the truth before it), then the most distinct
    anchor classes (``anchor_classes``), then summed IoU; or the best evidence ``rank`` when
    given, that key breaking ties (``rank_by_evidence: ties``: the evidence only breaks the
    ties of support and anchors).
    """
    hyp, i0, i1, iou = scored
    cands = []
    hyp_kept = hyp[keep]
    for cand in ranked:
        sel = keep[hyp_kept == cand]
        cands.append((i0[sel], i1[sel], float(iou[sel].sum())))
    los = _local_optimization(cands, q0, q1, free0, free1, conf, index1, classes)
    anchors = [int(anchor_classes(np.zeros(len(lo[0])), lo[0], classes, 1)[0]) for lo in los]
    key = [(len(lo[0]), a, lo[2]) for lo, a in zip(los, anchors)]
    if rank is not None and len(los) > 1 and conf["rank_by_evidence"] == "ties":
        # support and anchors first; the evidence breaks their ties, then summed IoU
        best = max(k[:2] for k in key)
        tied = [i for i, k in enumerate(key) if k[:2] == best]
        score = np.full(len(key), -np.inf)
        if len(tied) > 1:
            sc = rank([los[i][0] for i in tied], [los[i][1] for i in tied])
            score[tied] = np.nan_to_num(np.asarray(sc, np.float64), nan=-np.inf)
        key = [(k[0], k[1], sc, k[2]) for k, sc in zip(key, score)]
    elif rank is not None and len(los) > 1:  # evidence first, box support breaks ties
        score = np.asarray(rank([lo[0] for lo in los], [lo[1] for lo in los]), np.float64)
        key = [(sc, *k) for sc, k in zip(np.nan_to_num(score, nan=-np.inf), key)]
    i_best = max(range(len(los)), key=lambda i: key[i])  # the first on ties
    b0, b1, _ = los[i_best]
    return int(ranked[i_best]), (b0, b1)


def box_classes(objects0: dict, objects1: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The boxes' classes (``box_class``, absent: windows) of two images; None when every box
    of both has one class, where pairing by class changes nothing."""
    cls = []
    for obj in (objects0, objects1):
        m = len(np.asarray(obj["boxes"]).reshape(-1, 4, 2))
        c = obj.get("box_class")
        c = np.zeros(m, np.int64) if c is None else np.asarray(c, np.int64).reshape(-1)
        if len(c) != m:
            raise ValueError(f"{m} boxes but box_class has {len(c)} entries")
        cls.append(c)
    both = np.concatenate(cls)
    if len(both) == 0 or (both == both[0]).all():
        return None
    return cls[0], cls[1]


def match_boxes(
    objects0: dict,
    objects1: dict,
    conf: dict | None = None,
    rank: Callable[[list[np.ndarray], list[np.ndarray]], np.ndarray] | None = None,
    veto: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> BoxMatches:
    """Greedy object matching of the paper (Sec. 3.2) with a VP-constrained refit per homography.

    Only boxes of the same class (``box_class``, absent: windows) pair, in the hypotheses and
    in a homography's support. ``rank(b0s, b1s) -> (C,)``, when given, scores the locally
    optimised candidates of a round (image evidence, ``ogul.verify.EvidenceRanker``) and the
    best score wins instead of the largest support. ``veto(H, b0) -> bool``, when given, judges
    each fitted homography (H, its image-0 boxes): a vetoed one is still returned, but its boxes
    stay free and the hypotheses of its box pairs die, so the next round can find another.
    """
    conf = {**BOX_MATCH_DEFAULTS, **(conf or {})}
    q0 = np.asarray(objects0["boxes"], np.float64).reshape(-1, 4, 2)
    q1 = np.asarray(objects1["boxes"], np.float64).reshape(-1, 4, 2)
    m0, m1 = len(q0), len(q1)
    if m0 < 2 or m1 < 2:
        return BoxMatches()
    d0 = np.asarray(objects0.get("box_descriptors", np.zeros((0, m0))), np.float64)
    d1 = np.asarray(objects1.get("box_descriptors", np.zeros((0, m1))), np.float64)
    d0, d1 = d0.reshape(-1, m0), d1.reshape(-1, m1)
    valid0, valid1 = is_valid_quad(q0), is_valid_quad(q1)
    q0, q1 = np.nan_to_num(q0), np.nan_to_num(q1)
    cls = box_classes(objects0, objects1)
    pairs, H = plausible_hypotheses(q0, q1, d0, d1, valid0, valid1, conf, cls)
    index1 = BoxIndex(q1, valid1)
    lazy = _LazyScores(H, pairs, q0, q1, valid0, valid1, conf, index1, cls)
    logger.debug(f"Box matching: {m0}x{m1} boxes, {len(H)} hypotheses")
    used0, used1 = np.zeros(m0, bool), np.zeros(m1, bool)
    alive_h = np.ones(len(H), bool)
    out_H, out_hyp, out_pairs, out_vp = [], [], [], []
    n_max, n_vetoed = int(conf["max_homographies"]), 0
    while alive_h.any() and len(out_H) - n_vetoed < n_max and len(out_H) < 2 * n_max:
        ranked, keep, scored = _round_candidates(lazy, alive_h, used0, used1, conf)
        if len(ranked) == 0:
            break
        free0, free1 = valid0 & ~used0, valid1 & ~used1
        best, (b0, b1) = _best_of_round(
            ranked, keep, scored, q0, q1, free0, free1, conf, index1, rank, cls
        )
        vp0 = vp1 = None  # the VP pairs matter only to the VP-constrained refit
        if conf["vp_constraint"]:
            vp0, vp1 = _vp_pairs(b0, b1, objects0, objects1)
        H_fit, vp_used = refit_homography(H[best], q0[b0], q1[b1], vp0, vp1, conf)
        out_pairs.append(np.stack([b0, b1, np.full(len(b0), len(out_H))], 1))
        out_H.append(H_fit)
        out_hyp.append(H[best])
        out_vp.append(vp_used)
        if veto is not None and veto(H_fit, b0):
            n_vetoed += 1
            gen = np.isin(pairs[:, 0] * m1 + pairs[:, 1], b0 * m1 + b1)
            alive_h[best] = False
            alive_h &= ~gen
            continue
        used0[b0] = True
        used1[b1] = True
        # hypotheses generated by a box now explained are redundant with the kept homography
        alive_h &= ~used0[pairs[:, 0]] & ~used1[pairs[:, 1]]
    if not out_H:
        return BoxMatches()
    return BoxMatches(
        homographies=np.stack(out_H),
        hypotheses=np.stack(out_hyp),
        box_pairs=np.concatenate(out_pairs).astype(np.int64),
        support=np.array([len(bp) for bp in out_pairs], np.int64),
        vp_used=np.array(out_vp, np.uint8),
    )
