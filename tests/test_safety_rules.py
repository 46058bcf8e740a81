"""ogul.safety (issue 24): guided matches kept only near a homography refitted on them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul.safety import refit_guided, refit_homography, transfer_errors
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

torch.set_num_threads(1)

H_TRUE = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [2e-4, -1e-4, 1.0]])


def _plane_matches(rng: np.random.Generator, n: int, noise: float) -> tuple:
    """n points of image 0, their true image-1 points plus noise (px), and a box H 3 px off."""
    p0 = rng.uniform(50, 600, (n, 2))
    q = np.concatenate([p0, np.ones((n, 1))], 1) @ H_TRUE.T
    p1 = q[:, :2] / q[:, 2:] + rng.normal(0, noise, (n, 2))
    H_box = np.array([[1.0, 0, 3.0], [0, 1.0, -2.0], [0, 0, 1.0]]) @ H_TRUE
    return p0, p1, H_box


def test_refit_recovers_the_plane_and_drops_near_misses():
    """80 exact matches (0.3 px) and 40 near-misses 2-3 px off, guided by a box H ~3.6 px off:
    the refit H is within 0.3 px of the true one, every near-miss goes, the exact ones stay."""
    rng = np.random.default_rng(0)
    p0, p1, H_box = _plane_matches(rng, 120, 0.3)
    ang = rng.uniform(0, 2 * np.pi, 40)
    p1[80:] += rng.uniform(2.0, 3.0, (40, 1)) * np.stack([np.cos(ang), np.sin(ang)], 1)
    Hr = refit_homography(H_box, p0, p1, 1.5)
    q = np.concatenate([p0, np.ones((len(p0), 1))], 1) @ H_TRUE.T
    assert np.median(transfer_errors(Hr, p0, q[:, :2] / q[:, 2:])) < 0.3
    assert np.median(transfer_errors(H_box, p0, q[:, :2] / q[:, 2:])) > 3.0
    m0 = np.arange(120)
    drop = refit_guided(p0, p1, m0, np.ones(120, bool), np.zeros(120, int), H_box[None], 1.5)
    assert drop[80:].all()
    assert drop[:80].mean() < 0.05
    # all matches within 3 px of the box H would have been kept: none is beyond it
    assert (transfer_errors(H_box, p0[80:], p1[80:]) < 8).all()


def test_refit_leaves_a_homography_with_too_few_matches():
    """Fewer than refit_min_matches guided matches: nothing is dropped; rows that are not
    guided matches are never touched."""
    rng = np.random.default_rng(1)
    p0, p1, H_box = _plane_matches(rng, 34, 0.3)
    p1[:3] += 3.0 * np.array([[1.0, 0.0], [-0.6, 0.8], [0.0, -1.0]])  # near-misses
    p1[30:] += 40.0  # wrong, but not guided
    m0 = np.arange(34)
    guided = np.zeros(34, bool)
    guided[:6] = True
    drop = refit_guided(p0, p1, m0, guided, np.zeros(34, int), H_box[None], 1.5, min_matches=8)
    assert not drop.any()
    guided[:30] = True
    drop = refit_guided(p0, p1, m0, guided, np.zeros(34, int), H_box[None], 1.5, min_matches=8)
    assert drop[:3].all() and not drop[3:].any()


@pytest.fixture(scope="module")
def dusk_pair() -> dict:
    return make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=2.0)


def test_ogul_refit_keeps_nn_and_sharpens_guided(dusk_pair):
    """With guided_refit_px (and no refit_min_fraction) the guided matches are a subset of
    those without, every NN-ratio match is still kept, and the dropped guided matches are the
    far ones under the true H."""
    data = matcher_data(dusk_pair, True)
    base = OGuL({})(data)
    out = OGuL({"guided_refit_px": 1.5, "refit_min_fraction": 0.0})(data)
    m_b, m_o = base["matches0"][0].numpy(), out["matches0"][0].numpy()
    ref = NearestNeighbor({"ratio_threshold": 0.8})(data)["matches0"][0].numpy()
    assert ((m_o == ref) | (ref < 0)).all()
    g_b = base["diagnostics"]["match_source"] == 1
    g_o = out["diagnostics"]["match_source"] == 1
    assert g_o.sum() > 0 and not (g_o & ~g_b).any()
    gone = g_b & ~g_o & (m_o < 0)
    assert gone.sum() > 0
    kp0, kp1 = dusk_pair["kp0"], dusk_pair["kp1"]
    err_kept = transfer_errors(dusk_pair["H"], kp0[g_o], kp1[m_o[g_o]])
    err_gone = transfer_errors(dusk_pair["H"], kp0[gone], kp1[m_b[gone]])
    assert np.median(err_gone) > np.median(err_kept)


def test_ogul_refit_leaves_imprecise_planes(dusk_pair):
    """At the default refit_min_fraction (0.5) a homography whose guided matches mostly lie
    farther than guided_refit_px from its refit keeps them all: the output is OGuL's without
    the rule, bit for bit."""
    data = matcher_data(dusk_pair, True)
    base = OGuL({})(data)
    d = base["diagnostics"]
    kp0, kp1, m0 = dusk_pair["kp0"], dusk_pair["kp1"], base["matches0"][0].numpy()
    g = d["match_source"] == 1
    assert (transfer_errors(dusk_pair["H"], kp0[g], kp1[m0[g]]) < 1.5).mean() < 0.5
    out = OGuL({"guided_refit_px": 1.5})(data)
    assert torch.equal(out["matches0"], base["matches0"])


def _repeated_facade() -> dict:
    """A facade pair whose image 1 repeats every feature 70 px to the right with a slightly
    less similar descriptor, and whose image-1 boxes are those 70 px copies: the box homography
    is one period off, its guided matches look right, every mutual NN match contradicts it,
    and no NN match passes the ratio test (a repetitive facade seen by learned features)."""
    pair = make_facade_pair(2, grid=(3, 4), n_points=1500, n_clutter=500, desc_noise1=0.6)
    t = np.array([70.0, 0.0])
    gt = pair["gt"]
    dup = pair["desc1"].copy()
    dup[:, gt[:, 1]] -= 0.05 * pair["desc0"][:, gt[:, 0]]
    pair["kp1_true"] = pair["kp1"]
    pair["kp1"] = np.concatenate([pair["kp1"], pair["kp1"] + t])
    pair["desc1"] = np.concatenate([pair["desc1"], dup], 1).astype(np.float32)
    pair["objects1"] = {**pair["objects1"], "boxes": np.asarray(pair["objects1"]["boxes"]) + t}
    return pair


def test_mutual_nn_veto_rejects_a_homography_its_mutual_nn_contradict():
    """The shipped ``ogul-aliked`` veto, checked against every mutual NN match
    (nn_check_ratio None, 30 or more in the support): the one-period-off homography is vetoed
    and the output is exactly mutual NN; checked against the ratio-0.8 NN matches (none here,
    the ``aliked+ogul-rcheck`` conf) it adds wrong matches."""
    from ogul_hloc.match_features import confs
    from ogul_hloc.methods import method_conf

    pair = _repeated_facade()
    data = matcher_data(pair, True)
    conf = {k: v for k, v in confs["ogul-aliked"]["model"].items() if k != "name"}
    assert conf["nn_check_ratio"] is None and conf["nn_check_min_matches"] == 30
    rcheck = method_conf("aliked+ogul-rcheck")["matcher"]["model"]
    assert rcheck == {"nn_check_ratio": 0.8, "nn_check_min_matches": 12}
    ref = NearestNeighbor({})(data)["matches0"][0]
    assert (NearestNeighbor({"ratio_threshold": 0.8})(data)["matches0"][0] >= 0).sum() < 12
    out = OGuL(conf)(data)
    assert (out["diagnostics"]["candidate_status"] == 2).all()
    assert torch.equal(out["matches0"][0], ref)
    old = OGuL({**conf, **rcheck})(data)
    d = old["diagnostics"]
    g = d["match_source"] == 1
    assert (d["candidate_status"] == 0).any() and g.sum() > 50
    m0 = old["matches0"][0].numpy()
    assert (m0[g] >= len(pair["kp1_true"])).mean() > 0.7  # mostly the 70 px copies
