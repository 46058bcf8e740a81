"""OGuL's safety rules (issue 24): where no homography is verified, OGuL is exactly NN; NN
matches off the kept homographies' supports stay with ``keep_mutual_outside``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul import match_ogul
from ogul_hloc.ogul.guided import convex_hull, in_support
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def night_pair() -> dict:
    return make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=3.0)


@pytest.mark.parametrize("ratio", [0.8, None])
def test_no_verified_homography_gives_exactly_nn(night_pair, ratio):
    """Right boxes, but an evidence level no homography reaches: NN's matches, bit for bit."""
    data = matcher_data(night_pair, True)
    conf = {"verify_min_score": 1e9, "fallback_ratio_threshold": ratio, "unverified": "add"}
    ref = NearestNeighbor({"ratio_threshold": ratio})(data)
    before = OGuL(conf)(data)  # the unverified homographies add guided matches
    d = before["diagnostics"]
    assert len(d["candidate_status"]) > 0 and (d["candidate_status"] == 1).any()
    assert not torch.equal(before["matches0"], ref["matches0"])
    out = OGuL({**conf, "nn_below_evidence": True})(data)
    assert torch.equal(out["matches0"], ref["matches0"])
    assert torch.equal(out["matching_scores0"], ref["matching_scores0"])
    d = out["diagnostics"]
    assert d["homographies"].shape == (0, 3, 3) and (d["candidate_status"] >= 2).all()
    assert (d["match_source"] == 2 * (ref["matches0"][0].numpy() >= 0)).all()


def test_verified_homographies_still_guide(night_pair):
    """At the default evidence level the same pair keeps its homographies and beats NN."""
    data = matcher_data(night_pair, True)
    out = OGuL({"nn_below_evidence": True, "fallback_ratio_threshold": 0.8})(data)
    ref = NearestNeighbor({"ratio_threshold": 0.8})(data)
    assert len(out["diagnostics"]["homographies"]) > 0
    assert (out["matches0"] >= 0).sum() > (ref["matches0"] >= 0).sum()


@pytest.fixture(scope="module")
def dusk_pair() -> dict:
    return make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=2.0)


@pytest.mark.parametrize("keep_mutual", [False, True])
def test_every_nn_match_is_kept(dusk_pair, keep_mutual):
    """OGuL's output holds every NN-ratio match (SIFT conf) / every mutual NN match
    (``keep_mutual_nn``, the ALIKED conf), with homographies guiding the rest."""
    data = matcher_data(dusk_pair, True)
    out = OGuL({"keep_mutual_nn": keep_mutual})(data)["matches0"][0]
    ref = NearestNeighbor({"ratio_threshold": None if keep_mutual else 0.8})(data)["matches0"][0]
    kept = ref >= 0
    assert kept.sum() >= 10 and torch.equal(out[kept], ref[kept])
    assert (out >= 0).sum() > kept.sum()  # and guided matches beyond them


def _left_boxes(obj: dict, idx: list[int]) -> dict:
    """The object store of one image with only the boxes ``idx``."""
    out = dict(obj)
    for k in ("boxes", "box_scores", "box_source", "box_vps", "box_plane"):
        out[k] = np.asarray(obj[k])[idx]
    out["box_descriptors"] = np.asarray(obj["box_descriptors"])[:, idx]
    return out


def test_keep_mutual_outside_keeps_nn_off_the_supports(night_pair):
    """Boxes on the left half of the facade only: the kept homography's support covers part
    of the image. With ``keep_mutual_outside`` every mutual NN match whose image-0 keypoint
    lies outside the support stays (without it guided matches take some of their keypoints),
    and every NN-ratio match stays as before."""
    idx = [0, 1, 4, 5, 8, 9]  # the grid's two left columns (3 x 4 windows, row-major)
    obj0 = _left_boxes(night_pair["objects0"], idx)
    obj1 = _left_boxes(night_pair["objects1"], idx)
    f0 = {"keypoints": night_pair["kp0"], "descriptors": night_pair["desc0"]}
    f1 = {"keypoints": night_pair["kp1"], "descriptors": night_pair["desc1"]}
    base = match_ogul(f0, f1, obj0, obj1)
    out = match_ogul(f0, f1, obj0, obj1, conf={"keep_mutual_outside": True})
    d = out["diagnostics"]
    assert len(d["homographies"]) >= 1
    data = matcher_data(night_pair, True)
    mutual = NearestNeighbor({"ratio_threshold": None})(data)["matches0"][0].numpy()
    ratio = NearestNeighbor({"ratio_threshold": 0.8})(data)["matches0"][0].numpy()
    boxes0 = np.asarray(obj0["boxes"]).reshape(-1, 4, 2)
    far = mutual >= 0  # outside every support, with room to spare for its margins
    for h in range(len(d["homographies"])):
        hull = convex_hull(boxes0[d["box_pairs"][d["box_pairs"][:, 2] == h, 0]].reshape(-1, 2))
        far &= ~in_support(night_pair["kp0"], hull, 1.0, 20.0)
    m_base, m_out = base["matches0"].numpy(), out["matches0"].numpy()
    assert far.sum() >= 50
    assert np.array_equal(m_out[far], mutual[far])
    assert (m_base[far] != mutual[far]).sum() >= 10  # the key changes something
    kept = ratio >= 0
    assert np.array_equal(m_out[kept], ratio[kept]) and np.array_equal(m_base[kept], ratio[kept])
