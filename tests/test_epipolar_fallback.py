"""ogul.epipolar (issue 24): the epipolar-checked fallback of a pair without a homography."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.ogul import match_ogul
from ogul_hloc.ogul.epipolar import (
    consistent_with_fit,
    epipolar_fallback,
    fit_fundamental,
    sampson_distance,
)
from ogul_hloc.synth.facade_pair import make_facade_pair
from ogul_hloc.utils.io import empty_objects

torch.set_num_threads(1)

# the epipolar fallback alone, not added to the ratio fallback (union and else-mutual off)
PLAIN = {"fallback_epipolar_union": False, "fallback_epipolar_else_mutual": False}


@pytest.fixture(scope="module")
def night_pair_h() -> tuple[dict, dict, dict, dict]:
    """A synthetic night facade pair with boxes (OGuL keeps homographies on it)."""
    s = make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=3.0)
    f0 = {"keypoints": s["kp0"], "descriptors": s["desc0"]}
    f1 = {"keypoints": s["kp1"], "descriptors": s["desc1"]}
    return f0, f1, s["objects0"], s["objects1"]


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _rot(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return ry @ rx


def scene_pair(seed: int = 0, n: int = 800, n_clutter: int = 600, noise: float = 1.8) -> dict:
    """Two views of random 3D points (depth 4-12) with a known F, plus clutter.

    Descriptors: image 0 a random unit vector per point, image 1 the same plus ``noise`` times
    a random unit vector (then normalised), so NN finds many true and many wrong matches.
    Returns kp0/kp1 (N,2), desc0/desc1 (128,N) float32, gt (M,2) and the true F.
    """
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 400], [0, 600, 300], [0, 0, 1]])
    R, t = _rot(0.25, 0.05), np.array([-1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(4, 12, n)]
    x0 = X @ K.T
    x1 = (X @ R.T + t) @ K.T
    p0, p1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    p0 += rng.normal(0, 0.3, p0.shape)
    p1 += rng.normal(0, 0.3, p1.shape)
    F = np.linalg.inv(K).T @ _skew(t) @ R @ np.linalg.inv(K)
    d = rng.normal(size=(n, 128))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u = rng.normal(size=(n, 128))
    d1 = d + noise * u / np.linalg.norm(u, axis=1, keepdims=True)
    c0, c1 = rng.normal(size=(2, n_clutter, 128))
    desc0 = np.r_[d, c0]
    desc1 = np.r_[d1, c1]
    desc0 /= np.linalg.norm(desc0, axis=1, keepdims=True)
    desc1 /= np.linalg.norm(desc1, axis=1, keepdims=True)
    kp0 = np.r_[p0, rng.uniform((0, 0), (800, 600), (n_clutter, 2))]
    kp1 = np.r_[p1, rng.uniform((0, 0), (800, 600), (n_clutter, 2))]
    perm = rng.permutation(len(kp1))  # image 1's order shuffled
    inv = np.argsort(perm)
    return {
        "kp0": kp0,
        "kp1": kp1[perm],
        "desc0": desc0.T.astype(np.float32),
        "desc1": desc1[perm].T.astype(np.float32),
        "gt": np.c_[np.arange(n), inv[:n]],
        "F": F / np.linalg.norm(F),
    }


def _nn(s: dict, ratio: float | None) -> np.ndarray:
    data = {
        "descriptors0": torch.from_numpy(s["desc0"])[None],
        "descriptors1": torch.from_numpy(s["desc1"])[None],
    }
    return NearestNeighbor({"ratio_threshold": ratio, "do_mutual_check": True})(data)["matches0"][
        0
    ].numpy()


def _ogul(s: dict, conf: dict) -> np.ndarray:
    f0 = {"keypoints": s["kp0"], "descriptors": s["desc0"]}
    f1 = {"keypoints": s["kp1"], "descriptors": s["desc1"]}
    out = match_ogul(f0, f1, empty_objects(), empty_objects(), conf=conf)
    return out["matches0"].numpy()


def test_sampson_distance_is_zero_on_true_matches_and_grows_off_the_line():
    """Projections (0.3 px noise) have Sampson distance ~0 under the true F; a point of image 1
    moved 5 px off its epipolar line has 5 px split over both images: 5 ||l1|| / ||(l1, l0)||."""
    s = scene_pair(1, noise=0.5)
    F = s["F"]
    g = s["gt"]
    p0, p1 = s["kp0"][g[:, 0]], s["kp1"][g[:, 1]]
    d = sampson_distance(F, p0, p1)
    assert np.median(d) < 0.5
    line = np.c_[p0, np.ones(len(p0))] @ F.T
    n1 = np.linalg.norm(line[:, :2], axis=1)
    n0 = np.linalg.norm((np.c_[p1, np.ones(len(p1))] @ F)[:, :2], axis=1)
    moved = sampson_distance(F, p0, p1 + 5 * line[:, :2] / n1[:, None])
    expected = 5 * n1 / np.hypot(n1, n0)
    assert np.median(np.abs(moved - expected)) < 0.5
    assert (moved > 2.0).all()


def test_fallback_keeps_every_ratio_match_and_adds_only_consistent_mutual_ones():
    """On a 3D scene: the output holds every NN-ratio match, adds mutual NN matches, and each
    added one lies within a few px of the true F (most of them true matches)."""
    s = scene_pair(0)
    ratio, mutual = _nn(s, 0.8), _nn(s, None)
    assert (ratio >= 0).sum() >= 30 and (mutual >= 0).sum() > 2 * (ratio >= 0).sum()
    out = epipolar_fallback(s["kp0"], s["kp1"], ratio, mutual, 2.0, 20)
    assert out is not None
    r = ratio >= 0
    assert np.array_equal(out[r], ratio[r])
    added = np.nonzero((out >= 0) & ~r)[0]
    assert len(added) > 50
    assert np.array_equal(out[added], mutual[added])
    d_true = sampson_distance(s["F"], s["kp0"][added], s["kp1"][out[added]])
    assert np.quantile(d_true, 0.95) < 4.0
    gt = dict(map(tuple, s["gt"]))
    true_added = np.mean([gt.get(i) == out[i] for i in added])
    wrong_mutual = [i for i in np.nonzero(mutual >= 0)[0] if gt.get(i) != mutual[i]]
    dropped_wrong = np.mean([out[i] != mutual[i] for i in wrong_mutual])
    assert true_added > 0.8 and dropped_wrong > 0.8


def test_too_few_ratio_matches_give_none_and_match_ogul_gives_mutual_nn():
    """Fewer than min_inliers NN-ratio matches: no epipolar output; match_ogul then returns
    exactly the mutual NN matches (fallback ratio None) or NN with the 0.95 ratio."""
    s = scene_pair(2, noise=2.2)
    ratio, mutual = _nn(s, 0.8), _nn(s, None)
    n_ratio = int((ratio >= 0).sum())
    assert 8 <= n_ratio < 100
    assert epipolar_fallback(s["kp0"], s["kp1"], ratio, mutual, 2.0, n_ratio + 1) is None
    conf = {**PLAIN, "fallback_epipolar_px": 2.0, "fallback_epipolar_min_inliers": n_ratio + 1}
    out = _ogul(s, {**conf, "fallback_ratio_threshold": None})
    assert np.array_equal(out, mutual)
    out = _ogul(s, {**conf, "fallback_ratio_threshold": 0.95})
    assert np.array_equal(out, _nn(s, 0.95))


def test_match_ogul_without_boxes_runs_the_epipolar_fallback():
    """A pair without boxes (so without a homography) gets the epipolar fallback's matches
    through match_ogul: every NN-ratio match, a subset of mutual NN, more than NN-ratio."""
    s = scene_pair(0)
    ratio, mutual = _nn(s, 0.8), _nn(s, None)
    out = _ogul(s, {**PLAIN, "fallback_epipolar_px": 2.0, "fallback_epipolar_min_inliers": 20})
    ref = epipolar_fallback(s["kp0"], s["kp1"], ratio, mutual, 2.0, 20)
    assert np.array_equal(out, ref)
    assert (_ogul(s, {"fallback_epipolar_px": None}) == _nn(s, 0.95)).all()  # off: 0.95 alone


def test_default_fallback_is_the_ratio_fallback_plus_f_consistent_mutual_or_all_mutual():
    """OGuL's default fallback: on a 3D scene with an F, the 0.95 fallback plus the mutual NN
    matches within 3 px of F (``epipolar_fallback`` at 12 inliers); with too few NN-ratio
    matches for an F, every mutual NN match."""
    s = scene_pair(0)
    ratio, mutual, nn95 = _nn(s, 0.8), _nn(s, None), _nn(s, 0.95)
    epi = epipolar_fallback(s["kp0"], s["kp1"], ratio, mutual, 3.0, 12)
    assert epi is not None
    assert np.array_equal(_ogul(s, {}), np.where(nn95 >= 0, nn95, epi))
    s = scene_pair(2, noise=2.2)
    few = _nn(s, 0.8)
    n_ratio = int((few >= 0).sum())
    assert epipolar_fallback(s["kp0"], s["kp1"], few, _nn(s, None), 3.0, n_ratio + 1) is None
    assert np.array_equal(_ogul(s, {"fallback_epipolar_min_inliers": n_ratio + 1}), _nn(s, None))


def test_fit_fundamental_degenerate_input_is_none():
    """Fewer than 8 pairs, or all points identical: None, no exception."""
    p = np.zeros((20, 2))
    assert fit_fundamental(p[:5], p[:5], 2.0) is None
    assert fit_fundamental(p, p, 2.0) is None


def test_consistent_with_fit_judges_other_matches_by_the_fitted_f():
    """F fitted to true matches of the scene: true matches of other points pass, matches to a
    random keypoint mostly fail; too few fitting matches: None."""
    s = scene_pair(3)
    g = s["gt"]
    n0 = len(s["kp0"])
    fit = np.full(n0, -1)
    fit[g[:200, 0]] = g[:200, 1]
    test = np.full(n0, -1)
    test[g[200:, 0]] = g[200:, 1]
    ok = consistent_with_fit(s["kp0"], s["kp1"], fit, test, 2.0, 20)
    assert ok[g[200:, 0]].mean() > 0.95 and not ok[test < 0].any()
    rng = np.random.default_rng(0)
    wrong = np.full(n0, -1)
    wrong[g[200:, 0]] = rng.integers(0, len(s["kp1"]), len(g) - 200)
    bad = consistent_with_fit(s["kp0"], s["kp1"], fit, wrong, 2.0, 20)
    assert bad[g[200:, 0]].mean() < 0.1
    few = np.where(np.arange(n0) < 10, fit, -1)
    assert consistent_with_fit(s["kp0"], s["kp1"], few, test, 2.0, 20) is None


def test_additional_epipolar_check_drops_only_additional_matches(night_pair_h):
    """With homographies kept, ``additional_epipolar_px`` removes additional NN matches only:
    every guided match stays, and the additional ones left are a subset of those without it."""
    f0, f1, o0, o1 = night_pair_h
    base = match_ogul(f0, f1, o0, o1)
    out = match_ogul(f0, f1, o0, o1, conf={"additional_epipolar_px": 2.0})
    src0, src1 = base["diagnostics"]["match_source"], out["diagnostics"]["match_source"]
    m0, m1 = base["matches0"].numpy(), out["matches0"].numpy()
    assert len(base["diagnostics"]["homographies"]) > 0
    assert np.array_equal(m1[src0 != 2], m0[src0 != 2])
    kept_add = src1 == 2
    assert np.array_equal(m1[kept_add], m0[kept_add]) and (src0[kept_add] == 2).all()
    assert kept_add.sum() < (src0 == 2).sum()


def test_union_mode_is_the_ratio_fallback_plus_the_epipolar_matches():
    """fallback_epipolar_union: every match of the 0.95 fallback, plus each F-consistent mutual
    NN match (``epipolar_fallback``'s), nothing else."""
    s = scene_pair(0)
    ratio, mutual, nn95 = _nn(s, 0.8), _nn(s, None), _nn(s, 0.95)
    conf = {**PLAIN, "fallback_epipolar_px": 2.0, "fallback_epipolar_min_inliers": 20}
    out = _ogul(s, {**conf, "fallback_epipolar_union": True})
    epi = epipolar_fallback(s["kp0"], s["kp1"], ratio, mutual, 2.0, 20)
    assert np.array_equal(out, np.where(nn95 >= 0, nn95, epi))
    assert (out >= 0).sum() > max((nn95 >= 0).sum(), (epi >= 0).sum())


def test_union_else_mutual_gives_mutual_nn_without_an_f():
    """fallback_epipolar_else_mutual: with too few NN-ratio matches for F, exactly mutual NN;
    with an F, the same output as the union mode alone."""
    s = scene_pair(2, noise=2.2)
    ratio, mutual = _nn(s, 0.8), _nn(s, None)
    n_ratio = int((ratio >= 0).sum())
    conf = {"fallback_epipolar_px": 2.0, "fallback_epipolar_union": True}
    conf["fallback_epipolar_else_mutual"] = True
    out = _ogul(s, {**conf, "fallback_epipolar_min_inliers": n_ratio + 1})
    assert np.array_equal(out, mutual)
    s = scene_pair(0)
    conf["fallback_epipolar_min_inliers"] = 20
    conf_u = {**conf, "fallback_epipolar_else_mutual": False}
    assert np.array_equal(_ogul(s, conf), _ogul(s, conf_u))
