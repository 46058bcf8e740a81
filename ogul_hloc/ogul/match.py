"""``match_ogul``: OGuL on one image pair as a plain function (paper Sec. 3.2-3.4).

Box matching gives candidate homographies between facade planes; each is scored against its
own shifted projections (guided similarity, and gradient-orientation correlation when
``images`` are given) and verified or not; one that the confident NN matches in its support
contradict is vetoed; verified ones are refined on the images (ECC) and search within
``r_search_refined``. Guided matches of verified homographies may replace NN matches;
unverified ones only add matches to features NN left unmatched (``unverified``). NN matching
fills in the rest. A pair with no kept homography gets the fallback: NN with the ratio test
``fallback_ratio_threshold`` plus the mutual NN matches within ``fallback_epipolar_px`` of the
F fitted to its NN-ratio matches, or every mutual NN match where that F has too few inliers
(``ogul.epipolar``). Guarantee (issue 24): the matches always contain every NN-ratio match
(mutual, ratio 0.8; with ``keep_mutual_nn``, every mutual NN match), and a pair on which no
box homography is kept gets the fallback's NN matches and no others, so a wrong homography can
add matches but never take one of those away. The conf: ``ogul.conf.default_conf`` (grouped or
flat keys).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .. import logger
from ..utils.io import InputError
from ..utils.nn import topk_rows_cols
from .candidates import Candidates, PairEvidence, check_candidates, evidence_rules, refine_kept
from .conf import flat_conf
from .epipolar import consistent_with_fit, epipolar_fallback
from .guided import convex_hull, nn_on_remaining, similarity_matrix
from .nn_checks import appearance_veto, full_nn, keeps_nn, kept_nn
from .object_matching import BoxMatches, match_boxes
from .safety import apply_guided_refit
from .verify import (
    EvidenceRanker,
    candidate_diagnostics,
    charged_to,
    dilated_polygon,
    guided_with_trust,
)

SOURCE_NONE, SOURCE_GUIDED, SOURCE_ADDITIONAL = 0, 1, 2


def match_ogul(
    features0: dict,
    features1: dict,
    objects0: dict,
    objects1: dict,
    images: Any = None,
    conf: dict | None = None,
    names: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """OGuL matches of one pair: ``{"matches0", "matching_scores0", "diagnostics"}``.

    ``features*``: ``keypoints`` (N,2) and ``descriptors`` (D,N) (numpy or torch, hloc's
    layout; ``scores`` unused). ``objects*``: as ``utils.io.read_objects`` returns them
    (``boxes`` (B,4,2), ``box_descriptors`` (D,B), ...). ``images``: None, or one per image (a
    path, an array, an ``ImageEvidence`` or a callable returning one; read only if needed) for
    verification and refinement. ``names``: the pair, for messages. matches0 (N0,) long: the
    image-1 keypoint of each image-0 keypoint or -1; matching_scores0 (N0,) float. Diagnostics
    (numpy): homographies (H,3,3) used for guided matching, box_homographies (H,3,3) before
    refinement, box_pairs (P,3) [box0, box1, homography], homography_support / _vp / _refined
    (H,), homography_candidate (H,), match_source (N0,) 0 none / 1 guided / 2 additional,
    match_homography (N0,) or -1, num_vetoed (), and per candidate (kept, unverified, vetoed or
    rejected): candidate_homographies, candidate_final, candidate_box_pairs, candidate_status
    (0 verified, 1 unverified, 2 vetoed, 3 rejected), candidate_r_search, homography_score (its
    evidence z-score; NaN for a vetoed one, which is not verified); and ``timings``, seconds
    per stage (similarity, image reading, image maps, boxes, verification, top-k, refinement,
    guided, nn, other).
    """
    clock = _Clock()
    with charged_to(clock.charge):
        return _match_ogul(
            features0, features1, objects0, objects1, images, flat_conf(conf), names, clock
        )


def _match_ogul(
    features0: dict,
    features1: dict,
    objects0: dict,
    objects1: dict,
    images: Any,
    c: dict,
    names: tuple[str, str] | None,
    clock: _Clock,
) -> dict:
    """``match_ogul`` with its flat conf, timed by ``clock``."""
    kp0, kp1, sim, full_top = _features(features0, features1, c)
    clock.lap("similarity")
    obj0, obj1 = _checked_objects(objects0, objects1, names)
    ev = PairEvidence(images, c["verify_image_scale"])
    ranker = None
    if c["verify"] and c["rank_by_evidence"]:
        ranker = _ranker(obj0, obj1, kp0, kp1, sim, c, ev)
    cand = match_boxes(obj0, obj1, c, ranker, _greedy_veto(obj0, kp0, kp1, full_top, c))
    clock.lap("boxes")
    chk = check_candidates(cand, obj0, obj1, kp0, kp1, sim, c, ev, clock.lap, full_top)
    chk = evidence_rules(chk, c)
    st = _PairMatches.empty(len(kp0), chk.boxes.homographies)
    r_cand = np.full(len(cand), np.nan)
    if len(chk.boxes):
        r_cand[chk.kept_ids] = _guided_pass(st, chk, kp0, kp1, sim, c, ev, clock.lap)
    clock.lap("guided")
    n_kept = len(chk.boxes)
    fallback = n_kept == 0 and c["fallback_nn"]
    top = chk.top
    if top is None and (c["additional_matches"] or fallback):
        top = full_top()  # no candidate made NN's top-2 lists; the NN pass needs them (as NN does)
        clock.lap("top-k")
    union = bool(c["fallback_epipolar_union"])
    done = fallback and not union and _epipolar_pass(st, kp0, kp1, sim, top, c, False)
    remaining = n_kept == 0 or c["remaining_nn"]  # a fallback pair keeps none
    if not done and (c["additional_matches"] or fallback) and remaining:
        _nn_pass(st, sim, len(kp1), top, n_kept, c, kp0, kp1, chk.trusted)
    if fallback and union:  # the fallback's matches plus the F-consistent mutual NN ones
        _epipolar_pass(st, kp0, kp1, sim, top, c, c["fallback_epipolar_else_mutual"])
    clock.lap("nn")
    name0, name1 = names or (None, None)
    logger.debug(
        f"OGuL {name0} - {name1}: {n_kept} homographies, {int((st.source == 1).sum())} guided"
        f" + {int((st.source == 2).sum())} additional matches"
    )
    diagnostics = _diagnostics(cand, chk, st, r_cand)
    clock.lap("other")
    diagnostics["timings"] = dict(clock.laps)
    return {"matches0": st.m0, "matching_scores0": st.s0, "diagnostics": diagnostics}


def evidence_ranker(
    features0: dict,
    features1: dict,
    objects0: dict,
    objects1: dict,
    images: Any = None,
    conf: dict | None = None,
    names: tuple[str, str] | None = None,
) -> EvidenceRanker:
    """The evidence score (verification z) of box sets of one pair (``match_ogul``'s inputs)."""
    c = flat_conf(conf)
    kp0, kp1, sim, _ = _features(features0, features1, c)
    obj0, obj1 = _checked_objects(objects0, objects1, names)
    return _ranker(obj0, obj1, kp0, kp1, sim, c, PairEvidence(images, c["verify_image_scale"]))


def _greedy_veto(
    obj0: dict, kp0: np.ndarray, kp1: np.ndarray, full_top: TopK, c: dict
) -> Callable[[np.ndarray, np.ndarray], bool] | None:
    """The appearance veto of one fitted homography (H, its image-0 boxes) for box matching
    (``veto_in_greedy``), on the same NN matches as ``check_candidates``; None when off."""
    if not (c["nn_check"] and c["veto_in_greedy"] and len(kp0) and len(kp1)):
        return None
    nn: list[np.ndarray] = []

    def veto(H: np.ndarray, b0: np.ndarray) -> bool:
        if not nn:
            nn.append(full_nn(full_top(), len(kp0), c["nn_check_ratio"])[0])
        hull = convex_hull(obj0["boxes"][b0].reshape(-1, 2))
        return bool(appearance_veto(kp0, kp1, nn[0], H[None], [hull], c)[0])

    return veto


def _ranker(
    obj0: dict,
    obj1: dict,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: torch.Tensor,
    c: dict,
    ev: PairEvidence,
) -> EvidenceRanker:
    """An ``EvidenceRanker`` of one pair's boxes, features and (with images) images."""
    ev0, ev1 = ev.get()
    return EvidenceRanker(obj0["boxes"], obj1["boxes"], kp0, kp1, sim.numpy(), c, ev0, ev1)


def _features(f0: dict, f1: dict, c: dict) -> tuple[np.ndarray, np.ndarray, torch.Tensor, TopK]:
    """Keypoints of both images (float64 numpy), their descriptor similarity on the host, and
    the full matrix's top-2 lists, made on first use where the similarity ran (``c["device"]``)
    so that a GPU does the two full passes and only the lists come back."""
    kp0 = torch.as_tensor(f0["keypoints"]).double().cpu().numpy()
    kp1 = torch.as_tensor(f1["keypoints"]).double().cpu().numpy()
    desc0, desc1 = torch.as_tensor(f0["descriptors"]), torch.as_tensor(f1["descriptors"])
    sim = similarity_matrix(desc0, desc1, c["device"])
    return kp0, kp1, sim.cpu(), TopK(sim)


class TopK:
    """``topk_rows_cols(sim, 2)`` of one pair's similarity, computed once on its device and
    returned on the host (the call that needs it first pays)."""

    def __init__(self, sim: torch.Tensor) -> None:
        self.sim: torch.Tensor | None = sim
        self.lists: tuple[torch.Tensor, ...] | None = None

    def __call__(self) -> tuple[torch.Tensor, ...]:
        """(row_s, row_i, col_s, col_i) of the full matrix, on the CPU."""
        if self.lists is None:
            self.lists = tuple(t.cpu() for t in topk_rows_cols(self.sim, 2))
            self.sim = None  # the device copy is not needed any more
        return self.lists


def numpy_objects(obj: dict) -> dict[str, np.ndarray]:
    """Object-store dict with numpy arrays (accepts torch tensors, drops a batch dim of 1)."""
    out = {}
    for k, v in obj.items():
        if isinstance(v, torch.Tensor):
            v = v.detach().cpu().numpy()
        if k == "boxes":
            v = np.asarray(v, np.float64)
            v = v[0] if v.ndim == 4 and v.shape[0] == 1 else v
            v = v.reshape(-1, 4, 2)
        elif k == "box_descriptors":
            v = np.asarray(v)
            v = v[0] if v.ndim == 3 and v.shape[0] == 1 else v
        out[k] = v
    return out


def _checked_objects(obj0: dict, obj1: dict, names: tuple[str, str] | None) -> tuple[dict, dict]:
    """Both images' objects as numpy; box descriptors of two dimensions are refused, naming
    the pair (NaN/Inf boxes are refused where a store is read, ``utils.io.read_objects``)."""
    obj0, obj1 = numpy_objects(obj0), numpy_objects(obj1)
    d = []
    for obj in (obj0, obj1):
        desc = np.asarray(obj.get("box_descriptors", np.zeros((0, 0))))
        d.append(desc.shape[0] if desc.ndim == 2 and desc.shape[-1] else None)
    if d[0] is not None and d[1] is not None and d[0] != d[1]:
        name0, name1 = names or (None, None)
        raise InputError(
            f"Pair ({name0}, {name1}): box descriptors of dimension {d[0]} and {d[1]} "
            "cannot be compared (objects of two descriptor confs?)"
        )
    return obj0, obj1


def _guided_pass(
    st: _PairMatches,
    chk: Candidates,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: torch.Tensor,
    c: dict,
    ev: PairEvidence,
    lap: Callable[[str], None],
) -> np.ndarray:
    """Kept NN matches, then guided matches of the kept homographies; their radii
    (``lap``: the call's clock, for the refinement stage)."""
    boxes, hulls, trusted = chk.boxes, chk.hulls, chk.trusted
    pre0 = pre1 = None
    if keeps_nn(c):
        nn0 = kept_nn(kp0, kp1, chk.conf_nn, chk.mut_nn, boxes.homographies, hulls, c)
        keep = nn0 >= 0
        rows = torch.from_numpy(np.nonzero(keep)[0])
        st.m0[rows] = torch.from_numpy(nn0[keep])
        st.s0[rows] = (sim[rows, torch.from_numpy(nn0[keep])] + 1) / 2
        st.source[keep] = SOURCE_ADDITIONAL
        pre0, pre1 = keep, np.zeros(len(kp1), bool)
        pre1[nn0[keep]] = True
    lap("guided")
    Hs, radius, refined = refine_kept(boxes.homographies, hulls, trusted, c, ev)
    lap("refinement")
    if c["grow_refined"]:  # a refined homography holds beyond its boxes
        grow = c["grow_refined"]
        hulls = [dilated_polygon(h, grow, 0.0) if r else h for h, r in zip(hulls, refined)]
    g = guided_with_trust(
        kp0, kp1, sim.numpy(), Hs, hulls, c, trusted, pre0, pre1, chk.mut_nn, radius
    )
    g["refined"] = np.maximum(g["refined"], refined)
    g = apply_guided_refit(g, kp0, kp1, c)
    gm = (g["matches0"] >= 0) & (st.source == 0)
    st.m0[torch.from_numpy(gm)] = torch.from_numpy(g["matches0"][gm])
    st.s0[torch.from_numpy(gm)] = torch.from_numpy(g["scores0"][gm])
    st.source[gm] = SOURCE_GUIDED
    st.g = g
    return radius


def _nn_pass(
    st: _PairMatches,
    sim: torch.Tensor,
    n1: int,
    top: tuple[torch.Tensor, ...],
    n_kept: int,
    c: dict,
    kp0: np.ndarray,
    kp1: np.ndarray,
    trusted: np.ndarray,
) -> None:
    """NN matches among the features that guided matching left unmatched (with
    ``additional_epipolar_px``, and a kept homography: only those consistent with the F of
    the kept NN and verified guided matches, ``trusted``: the kept homographies' verification;
    ``top``: the similarity's top-2 lists, ``TopK``)."""
    ratio = c["nn"]["ratio_threshold"]
    if n_kept == 0 and c["fallback_ratio_threshold"] is not None:
        ratio = c["fallback_ratio_threshold"]
    used0 = st.source > 0
    used1 = np.zeros(n1, bool)
    used1[st.m0[st.m0 >= 0].numpy()] = True
    a0, a_s = nn_on_remaining(
        sim,
        used0,
        used1,
        ratio,
        c["nn"]["distance_threshold"],
        c["nn"]["do_mutual_check"],
        top,
    )
    add = (a0 >= 0) & (st.m0 < 0)
    px = c["additional_epipolar_px"]
    if n_kept and px is not None and add.any():
        hid = np.asarray(st.g["homography"])
        verified = (st.source == SOURCE_ADDITIONAL) | (
            (st.source == SOURCE_GUIDED) & np.asarray(trusted, bool)[np.maximum(hid, 0)]
        )
        fit = np.where(verified, st.m0.numpy(), -1)
        ok = consistent_with_fit(
            kp0,
            kp1,
            fit,
            torch.where(add, a0, torch.full_like(a0, -1)).numpy(),
            float(px),
            int(c["fallback_epipolar_min_inliers"]),
        )
        if ok is not None:
            add &= torch.from_numpy(ok)
    st.m0[add] = a0[add]
    st.s0[add] = a_s[add]
    st.source[add.numpy()] = SOURCE_ADDITIONAL


def _epipolar_pass(
    st: _PairMatches,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: torch.Tensor,
    top: tuple[torch.Tensor, ...],
    c: dict,
    else_mutual: bool = False,
) -> bool:
    """The epipolar-checked fallback (``ogul.epipolar``) of a pair without a kept homography,
    on the rows still unmatched (``top``: the similarity's top-2 lists, as the NN pass's); False
    when it is off or its F has too few inliers (then nothing is set, or with ``else_mutual``
    the mutual NN matches)."""
    px = c["fallback_epipolar_px"]
    if px is None or not len(kp0) or not len(kp1):
        return False
    ratio_nn, mutual_nn = full_nn(top, len(kp0), c["fallback_epipolar_ratio"])
    m0 = epipolar_fallback(
        kp0, kp1, ratio_nn, mutual_nn, float(px), int(c["fallback_epipolar_min_inliers"])
    )
    if m0 is None and not else_mutual:
        return False
    found = m0 is not None
    m0 = mutual_nn if m0 is None else m0
    rows = np.nonzero((m0 >= 0) & (st.m0.numpy() < 0))[0]
    r, m = torch.from_numpy(rows), torch.from_numpy(m0[rows])
    st.m0[r] = m
    st.s0[r] = ((sim[r, m] + 1) / 2).to(st.s0.dtype)
    st.source[rows] = SOURCE_ADDITIONAL
    return found


class _Clock:
    """Seconds per named stage of one call: ``lap(name)`` adds the time since the last lap,
    less what ``charge`` gave other stages meanwhile (the images, read where first needed)."""

    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.laps: dict[str, float] = {}
        self.charged = 0.0

    def lap(self, name: str) -> None:
        """Charge the time since the previous lap, less the charged seconds, to ``name``."""
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self.t - self.charged
        self.t, self.charged = now, 0.0

    def charge(self, name: str, seconds: float) -> None:
        """Charge ``seconds`` of the current lap to ``name`` instead."""
        self.laps[name] = self.laps.get(name, 0.0) + seconds
        self.charged += seconds


@dataclass
class _PairMatches:
    """The matches of one pair as they are built: image-0 matches, scores, source, guided info."""

    m0: torch.Tensor
    s0: torch.Tensor
    source: np.ndarray
    g: dict

    @classmethod
    def empty(cls, n0: int, homographies: np.ndarray) -> _PairMatches:
        """No match yet; no guided match of any of ``homographies``."""
        g = {"homography": np.full(n0, -1, np.int64), "homographies": homographies}
        g["refined"] = np.zeros(len(homographies), np.uint8)
        return cls(
            torch.full((n0,), -1, dtype=torch.long), torch.zeros(n0), np.zeros(n0, np.uint8), g
        )


def _diagnostics(cand: BoxMatches, chk: Candidates, st: _PairMatches, r_cand: np.ndarray) -> dict:
    """The diagnostics arrays of a pair (see ``match_ogul``)."""
    boxes, g = chk.boxes, st.g
    return {
        "homographies": np.asarray(g["homographies"], np.float64).reshape(-1, 3, 3),
        "box_homographies": boxes.homographies.reshape(-1, 3, 3),
        "box_pairs": boxes.box_pairs.reshape(-1, 3).astype(np.int64),
        "homography_support": boxes.support.astype(np.int64),
        "homography_vp": boxes.vp_used.astype(np.uint8),
        "homography_refined": np.asarray(g["refined"], np.uint8),
        "match_source": st.source,
        "match_homography": np.asarray(g["homography"], np.int64),
        "num_vetoed": np.array(int(chk.vetoed.sum()), np.int64),
        **candidate_diagnostics(cand, chk.status, chk.kept_ids, g, chk.score, r_cand),
    }
