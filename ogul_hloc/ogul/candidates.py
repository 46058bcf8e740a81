"""The candidate box homographies of a pair judged: verified or not, vetoed, dropped, refined.

``conf`` is OGuL's flat conf (``ogul.conf.flat_conf``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ..utils.nn import topk_rows_cols
from .guided import convex_hull
from .nn_checks import appearance_veto, full_nn, keeps_nn
from .object_matching import BoxMatches
from .refine import refine_homography, refined_radius
from .verify import (
    STATUS_REJECTED,
    STATUS_UNVERIFIED,
    STATUS_VETOED,
    ImageEvidence,
    dilated_polygon,
    image_evidence,
    score_candidates,
)


class PairEvidence:
    """The image evidence of both images, made on first use: ``get()`` -> (ev0, ev1).

    ``images``: None (no image evidence), or per image None, an ``ImageEvidence`` (at
    ``verify_image_scale``), an image path or array, or a callable returning an evidence or None.
    """

    def __init__(self, images: Any, scale: float) -> None:
        self.images, self.scale, self.ev = images, float(scale), None

    def get(self) -> tuple[ImageEvidence | None, ImageEvidence | None]:
        """(ev0, ev1); (None, None) without images."""
        if self.ev is None:
            if self.images is None:
                self.ev = (None, None)
            else:
                self.ev = tuple(self._one(im) for im in self.images)
        return self.ev

    def _one(self, image: Any) -> ImageEvidence | None:
        if image is None or isinstance(image, ImageEvidence):
            return image
        if callable(image):
            return image()
        return image_evidence(image, self.scale)


@dataclass
class Candidates:
    """The judged candidates of a pair, and what guided matching needs of them."""

    boxes: BoxMatches  # the kept homographies
    hulls: list  # their supports (hulls of their image-0 boxes)
    kept_ids: np.ndarray  # (H,) their candidate indices
    status: np.ndarray  # (C,) per candidate: verified / unverified / vetoed / rejected
    vetoed: np.ndarray  # (C,) bool
    score: np.ndarray  # (C,) evidence z-score (NaN without verification)
    trusted: np.ndarray  # (H,) verified
    top: tuple | None  # NN's top-2 per row and column, reused by the NN pass
    conf_nn: np.ndarray | None  # confident mutual NN matches0 (ratio nn_check_ratio)
    mut_nn: np.ndarray | None  # mutual NN matches0


def verify(
    cand: BoxMatches,
    hulls: list,
    obj1: dict,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: torch.Tensor,
    conf: dict,
    ev: PairEvidence,
    skip: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Evidence scores of every box homography but the ``skip`` ones (vetoed: NaN, and no
    image is read for them); all verified when ``verify`` is off."""
    n = len(cand)
    if not conf["verify"] or n == 0:
        return {"verified": np.ones(n, bool), "score": np.full(n, np.nan)}
    if skip is not None and np.all(skip):
        return {"verified": np.zeros(n, bool), "score": np.full(n, np.nan)}
    ev0, ev1 = ev.get()
    support1 = [cand.boxes_of(h)[1] for h in range(n)]
    return score_candidates(
        cand.homographies, hulls, support1, obj1["boxes"], kp0, kp1, sim.numpy(), conf, ev0, ev1,
        skip,
    )  # fmt: skip


def check_candidates(
    cand: BoxMatches,
    obj0: dict,
    obj1: dict,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: torch.Tensor,
    conf: dict,
    ev: PairEvidence,
    lap: Callable[[str], None],
    full_top: Callable[[], tuple[torch.Tensor, ...]] | None = None,
) -> Candidates:
    """Verify, veto and drop the candidate homographies (``lap(name)``: the call's clock, for
    the verification and top-k stages; ``full_top()``: the matrix's top-2 lists, made where
    the similarity lives, None: from ``sim``)."""
    n0, n1 = len(kp0), len(kp1)
    hulls = [
        convex_hull(obj0["boxes"][cand.boxes_of(h)[0]].reshape(-1, 2)) for h in range(len(cand))
    ]
    status = np.zeros(len(cand), np.uint8)
    vetoed = np.zeros(len(cand), bool)
    conf_nn = mut_nn = top = None

    def nn_lists() -> None:
        # NN's own top-2 lists (the same call, so exactly tied similarities of duplicate
        # keypoints come in NN's order); the NN pass on the remaining features reuses them
        # where both entries are free and searches the other rows / columns again
        nonlocal top, conf_nn, mut_nn
        if n0 and n1:
            top = full_top() if full_top is not None else topk_rows_cols(sim, 2)
        conf_nn, mut_nn = full_nn(top, n0, conf["nn_check_ratio"])
        lap("top-k")

    if len(cand) and conf["nn_check"]:  # the veto first: a vetoed homography is not verified
        nn_lists()
        vetoed = appearance_veto(kp0, kp1, conf_nn, cand.homographies, hulls, conf)
    ver = verify(cand, hulls, obj1, kp0, kp1, sim, conf, ev, vetoed)
    lap("verification")
    if len(cand) and conf_nn is None and (keeps_nn(conf) or not ver["verified"].all()):
        nn_lists()
    drop = vetoed | (~ver["verified"] & (conf["unverified"] == "drop"))
    status[~ver["verified"]] = STATUS_UNVERIFIED
    status[drop & ~vetoed] = STATUS_REJECTED
    status[vetoed] = STATUS_VETOED
    keep = np.nonzero(~drop)[0]
    return Candidates(
        boxes=subset_boxes(cand, keep) if drop.any() else cand,
        hulls=[hulls[i] for i in keep],
        kept_ids=keep,
        status=status,
        vetoed=vetoed,
        score=ver["score"],
        trusted=ver["verified"][keep],
        top=top,
        conf_nn=conf_nn,
        mut_nn=mut_nn,
    )


def evidence_rules(chk: Candidates, conf: dict) -> Candidates:
    """``chk`` after ``nn_below_evidence`` (no verified homography: none kept) and
    ``evidence_level`` (no unverified one below that z-score)."""
    if conf["nn_below_evidence"] and not chk.trusted.any():
        return kept_subset(chk, np.zeros(len(chk.kept_ids), bool))
    if conf["evidence_level"] is not None:
        z = np.nan_to_num(np.asarray(chk.score, np.float64)[chk.kept_ids], nan=-np.inf)
        return kept_subset(chk, chk.trusted | (z >= float(conf["evidence_level"])))
    return chk


def kept_subset(chk: Candidates, keep: np.ndarray) -> Candidates:
    """``chk`` with only the kept homographies where ``keep`` (the others become rejected)."""
    if keep.all():
        return chk
    ids = np.nonzero(keep)[0]
    status = chk.status.copy()
    status[chk.kept_ids[~keep]] = STATUS_REJECTED
    return replace(
        chk,
        boxes=subset_boxes(chk.boxes, ids),
        hulls=[chk.hulls[i] for i in ids],
        kept_ids=chk.kept_ids[ids],
        status=status,
        trusted=chk.trusted[ids],
    )


def subset_boxes(boxes: BoxMatches, keep: np.ndarray) -> BoxMatches:
    """BoxMatches restricted to the homographies in keep (box pairs renumbered)."""
    remap = -np.ones(len(boxes), np.int64)
    remap[keep] = np.arange(len(keep))
    bp = boxes.box_pairs[np.isin(boxes.box_pairs[:, 2], keep)].copy()
    bp[:, 2] = remap[bp[:, 2]]
    return BoxMatches(
        homographies=boxes.homographies[keep],
        hypotheses=boxes.hypotheses,
        box_pairs=bp,
        support=boxes.support[keep],
        vp_used=boxes.vp_used[keep],
    )


def refine_kept(
    Hs: np.ndarray, hulls: list, trusted: np.ndarray, conf: dict, ev: PairEvidence
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Verified homographies refined on the images (``refine``): (H, radius, refined)."""
    Hs = np.array(Hs, np.float64).reshape(-1, 3, 3)
    radius = np.full(len(Hs), float(conf["r_search"]))
    refined = np.zeros(len(Hs), np.uint8)
    if not conf["refine"] or not trusted.any():
        return Hs, radius, refined
    ev0, ev1 = ev.get()
    margin = (conf["support_margin"], conf["support_margin_px"])
    for h in np.nonzero(trusted)[0]:
        stats: dict = {}
        poly = dilated_polygon(hulls[h], *margin)
        Hs[h], ok = refine_homography(ev0, ev1, Hs[h], poly, conf, stats)
        if ok:
            radius[h] = refined_radius(stats.get("rho"), conf)
            refined[h] = 1
    return Hs, radius, refined
