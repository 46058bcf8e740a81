"""OGuL matcher: object-guided feature matching as an hloc-style matcher (conf name ``ogul``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .. import logger
from ..ogul.guided import (
    GUIDED_DEFAULTS,
    convex_hull,
    in_support,
    nn_on_remaining,
    similarity_matrix,
)
from ..ogul.object_matching import BOX_MATCH_DEFAULTS, match_boxes
from ..ogul.refine import REFINE_DEFAULTS, refine_homography
from ..ogul.safety import SAFETY_DEFAULTS, apply_guided_refit
from ..ogul.verify import (
    STATUS_REJECTED,
    STATUS_UNVERIFIED,
    STATUS_VETOED,
    VERIFY_DEFAULTS,
    EvidenceCache,
    EvidenceRanker,
    candidate_diagnostics,
    dilated_polygon,
    guided_with_trust,
    score_candidates,
)
from ..utils.base_model import BaseModel
from ..utils.nn import mutual_check, select_matches, topk_rows_cols

SOURCE_NONE, SOURCE_GUIDED, SOURCE_ADDITIONAL = 0, 1, 2


def _numpy_objects(obj: dict) -> dict[str, np.ndarray]:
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


class OGuL(BaseModel):
    """Object-Guided Local feature matching (paper Sec. 3.2-3.4), a drop-in for NN matching.

    Box matching gives candidate homographies between facade planes; each is scored against
    its own shifted projections (guided similarity, and gradient-orientation correlation when
    ``images`` is set) and verified or not; one that the confident NN matches in its support
    contradict is vetoed; verified ones are refined on the images (ECC) and search within
    ``r_search_refined``. Guided matches of verified homographies may replace NN matches;
    unverified ones only add matches to features NN left unmatched (``unverified``). NN
    matching fills in the rest (a pair with no kept homography: NN with the ratio test
    ``fallback_ratio_threshold``). Guarantee (issue 24): OGuL's matches always contain every
    NN-ratio match (mutual, ratio 0.8; with ``keep_mutual_nn``, the ALIKED conf, every mutual NN
    match), and a pair on which no box homography is kept gets exactly NN's matches (mutual;
    ratio ``fallback_ratio_threshold``: 0.95 SIFT, none ALIKED), so a wrong homography can add
    matches but never take one of those away; the ALIKED conf also vetoes a homography that
    at least 30 mutual NN matches in its support contradict. ``guided_refit_px``
    (``ogul.safety``, off: measured, not kept) keeps guided matches near a refit homography.
    ``nn_below_evidence`` / ``evidence_level``
    (off: measured, not kept) make a pair without a verified / supported homography NN.
    Conf keys are documented where they are defined
    (``ogul.object_matching.BOX_MATCH_DEFAULTS``, ``ogul.guided.GUIDED_DEFAULTS``,
    ``ogul.verify.VERIFY_DEFAULTS``, ``ogul.refine.REFINE_DEFAULTS``, and below).
    ``timings``: seconds per stage of the call (similarity, boxes, verification, top-k,
    guided, nn, other; not stored). Diagnostics (``return_diagnostics``), stored as ``ogul_*``
    datasets next to ``matches0``:
    homographies (H,3,3) used for guided matching, box_homographies (H,3,3) before refinement,
    box_pairs (P,3) [box0, box1, homography], homography_support / _vp / _refined (H,),
    homography_candidate (H,) candidate index, match_source (N0,) 0 none / 1 guided /
    2 additional, match_homography (N0,) homography id or -1, num_vetoed (), and for every
    candidate (kept, unverified, vetoed or rejected): candidate_homographies, candidate_final,
    candidate_box_pairs, candidate_status (0 verified, 1 unverified, 2 vetoed, 3 rejected),
    candidate_r_search and homography_score (its evidence z-score).
    """

    default_conf = {
        # object store (objects.h5); objects0 / objects1 dicts in the data dict take precedence
        "objects": None,
        **BOX_MATCH_DEFAULTS,
        **{k: v for k, v in GUIDED_DEFAULTS.items() if k not in BOX_MATCH_DEFAULTS},
        # NN matching (the ``nn`` sub-conf) among the features that are not guided-matched
        "additional_matches": True,
        # with no homography (e.g. < 2 boxes in an image) return plain NN matches
        "fallback_nn": True,
        "nn": {"ratio_threshold": None, "distance_threshold": None, "do_mutual_check": True},
        # ratio test of those NN matches on a pair where no homography is kept (None: the
        # ``nn`` conf's); there SIFT's plain mutual NN matches are mostly ambiguous ones
        "fallback_ratio_threshold": 0.95,
        # a pair where no homography is verified gets exactly the fallback NN matches (the
        # unverified homographies add nothing there)
        "nn_below_evidence": False,
        # an unverified homography whose evidence z-score is below this level adds nothing (None:
        # every unverified one may add); a pair left without homographies gets the fallback NN
        "evidence_level": None,
        # add the ``diagnostics`` arrays to the output
        "return_diagnostics": True,
        # where the descriptor similarity runs (None: CUDA when available); the rest is CPU
        "device": None,
        # appearance check (beyond the paper): drop a homography when at least nn_check_min_matches
        # confident NN matches (mutual, ratio nn_check_ratio) lie in its support and fewer than
        # nn_check_min_fraction of them agree with it within nn_check_radius px (a facade grid
        # shifted by one window)
        "nn_check": True,
        "nn_check_ratio": 0.8,
        "nn_check_min_matches": 12,
        "nn_check_min_fraction": 0.3,
        "nn_check_radius": 20.0,
        # keep the confident NN matches before guided matching, so guided matching only fills in
        # where appearance alone is ambiguous (False: the paper's order); needs additional_matches
        "keep_confident_nn": True,
        # keep every mutual NN match before guided matching (learned descriptors, conf
        # ``ogul-aliked``; acts whatever keep_confident_nn says); needs additional_matches
        "keep_mutual_nn": False,
        **VERIFY_DEFAULTS,
        **REFINE_DEFAULTS,
        **SAFETY_DEFAULTS,
    }
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]
    # per-keypoint diagnostics of image 0 and their value for a keypoint left out of matching
    keypoint_diagnostics = {"match_source": SOURCE_NONE, "match_homography": -1}

    def _init(self, conf: dict) -> None:
        if not conf["additional_matches"] and (conf["keep_confident_nn"] or conf["keep_mutual_nn"]):
            # kept NN matches are additional matches: without them only guided matches remain
            logger.debug("OGuL: additional_matches off, so no NN match is kept before guided ones")

    def _objects(self, data: dict, i: int) -> dict[str, np.ndarray]:
        key = f"objects{i}"
        if key in data and data[key] is not None:
            return _numpy_objects(data[key])
        path = self.conf["objects"]
        name = data.get(f"name{i}")
        if path is None or name is None:
            raise ValueError(
                f"OGuL needs boxes for image {name!r}: set conf['objects'] to an object store "
                f"or pass '{key}' in the data dict."
            )
        if isinstance(name, (list, tuple)):
            name = name[0]
        from ..utils.io import read_objects

        return _numpy_objects(read_objects(path, name))

    def _features(self, data: dict) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
        """Keypoints of both images (float64 numpy) and their descriptor similarity (CPU)."""
        kp0 = torch.as_tensor(data["keypoints0"])[0].double().cpu().numpy()
        kp1 = torch.as_tensor(data["keypoints1"])[0].double().cpu().numpy()
        desc0 = torch.as_tensor(data["descriptors0"])[0]
        desc1 = torch.as_tensor(data["descriptors1"])[0]
        return kp0, kp1, similarity_matrix(desc0, desc1, self.conf["device"]).cpu()

    def _forward(self, data: dict) -> dict:
        clock = _Clock()
        kp0, kp1, sim = self._features(data)
        clock.lap("similarity")
        obj0, obj1 = _checked_pair(self._objects(data, 0), self._objects(data, 1), data)
        cand = match_boxes(obj0, obj1, self.conf, self._ranker(data, obj0, obj1, kp0, kp1, sim))
        clock.lap("boxes")
        chk = self._check_candidates(data, cand, obj0, obj1, kp0, kp1, sim, clock)
        if self.conf["nn_below_evidence"] and not chk["trusted"].any():
            chk = _without_homographies(chk)
        elif self.conf["evidence_level"] is not None:
            chk = _above_evidence(chk, float(self.conf["evidence_level"]))
        st = _PairMatches.empty(len(kp0), chk["boxes"].homographies)
        r_cand = np.full(len(cand), np.nan)
        if len(chk["boxes"]):
            r_cand[chk["kept_ids"]] = self._guided_pass(data, st, chk, kp0, kp1, sim)
        clock.lap("guided")
        boxes = chk["boxes"]
        if self.conf["additional_matches"] or (len(boxes) == 0 and self.conf["fallback_nn"]):
            self._nn_pass(st, sim, len(kp1), chk["top"], len(boxes))
        clock.lap("nn")
        logger.debug(
            f"OGuL {data.get('name0')} - {data.get('name1')}: {len(boxes)} homographies, "
            f"{int((st.source == 1).sum())} guided + {int((st.source == 2).sum())} additional "
            "matches"
        )
        out = {"matches0": st.m0[None], "matching_scores0": st.s0[None]}
        if self.conf["return_diagnostics"]:
            out["diagnostics"] = _diagnostics(cand, chk, st, r_cand)
        clock.lap("other")
        out["timings"] = dict(clock.laps)
        return out

    def _keeps_nn(self) -> bool:
        """Whether NN matches are kept before guided matching."""
        keep = self.conf["keep_confident_nn"] or self.conf["keep_mutual_nn"]
        return bool(keep and self.conf["additional_matches"])

    def _check_candidates(self, data, cand, obj0, obj1, kp0, kp1, sim, clock) -> dict:
        """Verify, veto and drop the candidate homographies; what guided matching needs
        (``clock``: the call's ``_Clock``, for the verification and top-k laps)."""
        n0, n1 = len(kp0), len(kp1)
        hulls = [
            convex_hull(obj0["boxes"][cand.boxes_of(h)[0]].reshape(-1, 2)) for h in range(len(cand))
        ]
        status = np.zeros(len(cand), np.uint8)
        vetoed = np.zeros(len(cand), bool)
        conf_nn = mut_nn = top = None
        ver = self._verify(data, cand, hulls, obj1, kp0, kp1, sim)
        clock.lap("verification")
        if len(cand) and (self.conf["nn_check"] or self._keeps_nn() or not ver["verified"].all()):
            # NN's own top-2 lists (the same call, so exactly tied similarities of duplicate
            # keypoints come in NN's order); the NN pass on the remaining features reuses them
            # where both entries are free and searches the other rows / columns again
            top = topk_rows_cols(sim, 2) if n0 and n1 else None
            conf_nn, mut_nn = self._full_nn(top, n0)
        clock.lap("top-k")
        if len(cand) and self.conf["nn_check"]:
            vetoed = self._appearance_veto(kp0, kp1, conf_nn, cand.homographies, hulls)
        drop = vetoed | (~ver["verified"] & (self.conf["unverified"] == "drop"))
        status[~ver["verified"]] = STATUS_UNVERIFIED
        status[drop & ~vetoed] = STATUS_REJECTED
        status[vetoed] = STATUS_VETOED
        keep = np.nonzero(~drop)[0]
        boxes = _subset_boxes(cand, keep) if drop.any() else cand
        return {
            "boxes": boxes,
            "hulls": [hulls[i] for i in keep],
            "kept_ids": keep,
            "status": status,
            "vetoed": vetoed,
            "score": ver["score"],
            "trusted": ver["verified"][keep],
            "top": top,
            "conf_nn": conf_nn,
            "mut_nn": mut_nn,
        }

    def _guided_pass(self, data, st: _PairMatches, chk: dict, kp0, kp1, sim) -> np.ndarray:
        """Kept NN matches, then guided matches of the kept homographies; their radii."""
        boxes, hulls, trusted = chk["boxes"], chk["hulls"], chk["trusted"]
        n1 = len(kp1)
        pre0 = pre1 = None
        if self._keeps_nn():
            conf_nn = self._with_consistent_mutual(
                kp0, kp1, chk["conf_nn"], chk["mut_nn"], boxes, hulls
            )
            keep = conf_nn >= 0
            rows = torch.from_numpy(np.nonzero(keep)[0])
            st.m0[rows] = torch.from_numpy(conf_nn[keep])
            st.s0[rows] = (sim[rows, torch.from_numpy(conf_nn[keep])] + 1) / 2
            st.source[keep] = SOURCE_ADDITIONAL
            pre0, pre1 = keep, np.zeros(n1, bool)
            pre1[conf_nn[keep]] = True
        Hs, radius, refined = self._refine(data, boxes.homographies, hulls, trusted)
        if self.conf["grow_refined"]:  # a refined homography holds beyond its boxes
            g_ = self.conf["grow_refined"]
            hulls = [dilated_polygon(h, g_, 0.0) if r else h for h, r in zip(hulls, refined)]
        g = guided_with_trust(
            kp0, kp1, sim.numpy(), Hs, hulls, self.conf, trusted, pre0, pre1, chk["mut_nn"], radius
        )
        g["refined"] = np.maximum(g["refined"], refined)
        g = apply_guided_refit(g, kp0, kp1, self.conf)
        gm = (g["matches0"] >= 0) & (st.source == 0)
        st.m0[torch.from_numpy(gm)] = torch.from_numpy(g["matches0"][gm])
        st.s0[torch.from_numpy(gm)] = torch.from_numpy(g["scores0"][gm])
        st.source[gm] = SOURCE_GUIDED
        st.g = g
        return radius

    def _nn_pass(self, st: _PairMatches, sim, n1: int, top, n_kept: int) -> None:
        """NN matches among the features that guided matching left unmatched."""
        c = self.conf["nn"]
        ratio = c["ratio_threshold"]
        if n_kept == 0 and self.conf["fallback_ratio_threshold"] is not None:
            ratio = self.conf["fallback_ratio_threshold"]
        used0 = st.source > 0
        used1 = np.zeros(n1, bool)
        used1[st.m0[st.m0 >= 0].numpy()] = True
        a0, a_s = nn_on_remaining(
            sim, used0, used1, ratio, c["distance_threshold"], c["do_mutual_check"], top=top
        )
        add = (a0 >= 0) & (st.m0 < 0)
        st.m0[add] = a0[add]
        st.s0[add] = a_s[add]
        st.source[add.numpy()] = SOURCE_ADDITIONAL

    def _evidence(self, data: dict):
        """Image evidence of both images (None, None without ``images`` or when unreadable)."""
        root = self.conf["images"]
        names = [data.get(f"name{i}") for i in (0, 1)]
        names = [n[0] if isinstance(n, (list, tuple)) else n for n in names]
        if root is None or None in names:
            return None, None
        if not hasattr(self, "_evidence_cache"):
            self._evidence_cache = EvidenceCache()
        s = self.conf["verify_image_scale"]
        return tuple(self._evidence_cache.get(root, n, s) for n in names)

    def _refine(self, data, Hs, hulls, trusted):
        """Verified homographies refined on the images (``refine``): (H, radius, refined)."""
        Hs = np.array(Hs, np.float64).reshape(-1, 3, 3)
        radius = np.full(len(Hs), float(self.conf["r_search"]))
        refined = np.zeros(len(Hs), np.uint8)
        if not self.conf["refine"] or not trusted.any():
            return Hs, radius, refined
        ev0, ev1 = self._evidence(data)
        margin = (self.conf["support_margin"], self.conf["support_margin_px"])
        for h in np.nonzero(trusted)[0]:
            Hs[h], ok = refine_homography(
                ev0, ev1, Hs[h], dilated_polygon(hulls[h], *margin), self.conf
            )
            if ok:
                radius[h] = self.conf["r_search_refined"]
                refined[h] = 1
        return Hs, radius, refined

    def _ranker(self, data, obj0, obj1, kp0, kp1, sim):
        """Evidence ranking of the box-homography candidates (``rank_by_evidence``), or None."""
        if not (self.conf["verify"] and self.conf["rank_by_evidence"]):
            return None
        return self._evidence_ranker(data, obj0, obj1, kp0, kp1, sim)

    def _evidence_ranker(self, data, obj0, obj1, kp0, kp1, sim) -> EvidenceRanker:
        """An ``EvidenceRanker`` of one pair's boxes, features and (with ``images``) images."""
        ev0, ev1 = self._evidence(data)
        return EvidenceRanker(
            obj0["boxes"], obj1["boxes"], kp0, kp1, sim.numpy(), self.conf, ev0, ev1
        )

    def evidence_ranker(self, data: dict) -> EvidenceRanker:
        """The evidence score (verification z) of box sets of one pair, from its data dict."""
        kp0, kp1, sim = self._features(data)
        obj0, obj1 = _checked_pair(self._objects(data, 0), self._objects(data, 1), data)
        return self._evidence_ranker(data, obj0, obj1, kp0, kp1, sim)

    def _verify(self, data, boxes, hulls, obj1, kp0, kp1, sim) -> dict[str, np.ndarray]:
        """Evidence scores of every box homography; all verified when ``verify`` is off."""
        n = len(boxes)
        if not self.conf["verify"] or n == 0:
            return {"verified": np.ones(n, bool), "score": np.full(n, np.nan)}
        ev0, ev1 = self._evidence(data)
        support1 = [boxes.boxes_of(h)[1] for h in range(n)]
        return score_candidates(
            boxes.homographies,
            hulls,
            support1,
            obj1["boxes"],
            kp0,
            kp1,
            sim.numpy(),
            self.conf,
            ev0,
            ev1,
        )

    def _full_nn(self, top, n0: int) -> tuple[np.ndarray, np.ndarray]:
        """Mutual NN matches0 on the full matrix: with the ratio test nn_check_ratio, and without.

        Both come from ``top``, one top-2 pass over the rows and the columns of the similarity.
        """
        if top is None:
            none = -np.ones(n0, np.int64)
            return none, none.copy()
        row_s, row_i, col_s, col_i = top
        out = []
        for ratio, k in ((self.conf["nn_check_ratio"], 2), (None, 1)):
            m0, _ = select_matches(row_s[:, :k], row_i[:, :k], ratio, None)
            m1, _ = select_matches(col_s[:, :k], col_i[:, :k], ratio, None)
            out.append(mutual_check(m0, m1).numpy())
        return out[0], out[1]

    def _agreement(self, p0, p1, H, hull) -> tuple[np.ndarray, np.ndarray]:
        """Per match p0 -> p1: inside H's support, and |H(p0) - p1| in px (inf if undefined)."""
        inside = in_support(p0, hull, self.conf["support_margin"], self.conf["support_margin_px"])
        q = np.concatenate([p0, np.ones((len(p0), 1))], 1) @ np.asarray(H).T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(q[:, :2] / q[:, 2:3] - p1, axis=1)
        return inside, np.nan_to_num(err, nan=np.inf)

    def _with_consistent_mutual(self, kp0, kp1, conf_nn, mut_nn, boxes, hulls) -> np.ndarray:
        """Confident NN matches plus mutual NN matches that a kept homography agrees with.

        With ``keep_mutual_nn`` every mutual NN match is kept.
        """
        if self.conf["keep_mutual_nn"]:
            return np.where(mut_nn >= 0, mut_nn, conf_nn)
        out = conf_nn.copy()
        idx = np.nonzero((mut_nn >= 0) & (out < 0))[0]
        if len(idx) == 0:
            return out
        p0, p1 = kp0[idx], kp1[mut_nn[idx]]
        agree = np.zeros(len(idx), bool)
        for H, hull in zip(boxes.homographies, hulls):
            inside, err = self._agreement(p0, p1, H, hull)
            agree |= inside & (err < self.conf["r_search"])
        out[idx[agree]] = mut_nn[idx[agree]]
        return out

    def _appearance_veto(self, kp0, kp1, m, Hs, hulls) -> np.ndarray:
        """(H,) True for homographies that most confident NN matches in their support reject."""
        c = self.conf
        idx = np.nonzero(m >= 0)[0]
        veto = np.zeros(len(Hs), bool)
        if len(idx) < c["nn_check_min_matches"]:
            return veto
        p0, p1 = kp0[idx], kp1[m[idx]]
        for h, (H, hull) in enumerate(zip(Hs, hulls)):
            inside, err = self._agreement(p0, p1, H, hull)
            if inside.sum() < c["nn_check_min_matches"]:
                continue
            frac = float(np.mean(err[inside] < c["nn_check_radius"]))
            veto[h] = frac < c["nn_check_min_fraction"]
        return veto


def _checked_pair(obj0: dict, obj1: dict, data: dict) -> tuple[dict, dict]:
    """The objects of both images, after ``_check_box_descriptors``."""
    _check_box_descriptors(obj0, obj1, data.get("name0"), data.get("name1"))
    return obj0, obj1


def _check_box_descriptors(obj0: dict, obj1: dict, name0, name1) -> None:
    """Refuse box descriptors of different dimensions, naming the pair.

    (NaN/Inf boxes are refused where a store is read, ``utils.io.read_objects``.)
    """
    from ..utils.io import InputError

    d = []
    for obj in (obj0, obj1):
        desc = np.asarray(obj.get("box_descriptors", np.zeros((0, 0))))
        d.append(desc.shape[0] if desc.ndim == 2 and desc.shape[-1] else None)
    if d[0] is not None and d[1] is not None and d[0] != d[1]:
        raise InputError(
            f"Pair ({name0}, {name1}): box descriptors of dimension {d[0]} and {d[1]} "
            "cannot be compared (objects of two descriptor confs?)"
        )


def _without_homographies(chk: dict) -> dict:
    """``chk`` with no kept homography (the unverified ones dropped): the pair gets NN."""
    return _kept_subset(chk, np.zeros(len(chk["kept_ids"]), bool))


def _above_evidence(chk: dict, level: float) -> dict:
    """``chk`` without the unverified homographies whose evidence z-score is below ``level``."""
    z = np.nan_to_num(np.asarray(chk["score"], np.float64)[chk["kept_ids"]], nan=-np.inf)
    return _kept_subset(chk, chk["trusted"] | (z >= level))


def _kept_subset(chk: dict, keep: np.ndarray) -> dict:
    """``chk`` with only the kept homographies where ``keep`` (the others become rejected)."""
    if keep.all():
        return chk
    ids = np.nonzero(keep)[0]
    drop = chk["kept_ids"][~keep]
    status = chk["status"].copy()
    status[drop] = STATUS_REJECTED
    return {
        **chk,
        "boxes": _subset_boxes(chk["boxes"], ids),
        "hulls": [chk["hulls"][i] for i in ids],
        "kept_ids": chk["kept_ids"][ids],
        "status": status,
        "trusted": chk["trusted"][ids],
    }


def _subset_boxes(boxes, keep: np.ndarray):
    """BoxMatches restricted to the homographies in keep (box pairs renumbered)."""
    from ..ogul.object_matching import BoxMatches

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


class _Clock:
    """Seconds per named stage of one call: ``lap(name)`` adds the time since the last lap."""

    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        """Charge the time since the previous lap to ``name``."""
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self.t
        self.t = now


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


def _diagnostics(cand, chk: dict, st: _PairMatches, r_cand: np.ndarray) -> dict:
    """The ``diagnostics`` arrays of a pair (see the OGuL docstring)."""
    boxes, g = chk["boxes"], st.g
    return {
        "homographies": np.asarray(g["homographies"], np.float64).reshape(-1, 3, 3),
        "box_homographies": boxes.homographies.reshape(-1, 3, 3),
        "box_pairs": boxes.box_pairs.reshape(-1, 3).astype(np.int64),
        "homography_support": boxes.support.astype(np.int64),
        "homography_vp": boxes.vp_used.astype(np.uint8),
        "homography_refined": np.asarray(g["refined"], np.uint8),
        "match_source": st.source,
        "match_homography": np.asarray(g["homography"], np.int64),
        "num_vetoed": np.array(int(chk["vetoed"].sum()), np.int64),
        **candidate_diagnostics(cand, chk["status"], chk["kept_ids"], g, chk["score"], r_cand),
    }
