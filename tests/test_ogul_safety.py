"""OGuL's safety rule (issue 24): where no homography is verified, OGuL is exactly NN."""

from __future__ import annotations

import pytest
import torch

from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def night_pair() -> dict:
    return make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=3.0)


@pytest.mark.parametrize("ratio", [0.8, None])
def test_no_verified_homography_gives_exactly_nn(night_pair, ratio):
    """Right boxes, but an evidence level no homography reaches: NN's matches, bit for bit
    (without the epipolar fallback, which adds to them)."""
    data = matcher_data(night_pair, True)
    conf = {"verify_min_score": 1e9, "fallback_ratio_threshold": ratio, "unverified": "add"}
    conf["fallback_epipolar_px"] = None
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
