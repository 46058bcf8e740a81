"""Tests of box-homography verification, refinement and the drop-in safety of OGuL: periodic
facades with known ground truth, where a homography shifted by one window must lose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from ogul_hloc import match_features
from ogul_hloc.benchmarks.wxbs_diagnose import hypothesis_census
from ogul_hloc.geometry.quads import is_valid_quad
from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul.box_index import BoxIndex
from ogul_hloc.ogul.candidates import PairEvidence, refine_kept
from ogul_hloc.ogul.guided import convex_hull, similarity_matrix
from ogul_hloc.ogul.homography import corner_error, project
from ogul_hloc.ogul.object_matching import (
    match_boxes,
    score_hypotheses,
    top_k_stable,
)
from ogul_hloc.ogul.refine import REFINE_DEFAULTS, ecc_align, refine_homography, refined_radius
from ogul_hloc.ogul.verify import (
    STATUS_UNVERIFIED,
    contrast_weight,
    dilated_polygon,
    guided_with_trust,
    image_evidence,
    orientation_field,
    orientation_scores,
    score_candidates,
)
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data
from ogul_hloc.utils.io import empty_objects

torch.set_num_threads(1)

PERIOD = (90.0, 110.0)  # window period of the facade, facade pixels (x, y)


def _translation(d) -> np.ndarray:
    return np.array([[1.0, 0, d[0]], [0, 1.0, d[1]], [0, 0, 1.0]])


def _facade(rng: np.random.Generator, night: bool) -> tuple[np.ndarray, np.ndarray]:
    """A 640x520 facade of 4x6 windows (frames, mullions at random heights, a door), by day or
    by night (dark wall, lit windows: contrast reversed). Returns the image and window quads."""
    h, w = 520, 640
    wall = cv2.GaussianBlur(rng.uniform(120, 170, (h, w)).astype(np.float32), (0, 0), 3)
    img = wall.copy()
    quads = []
    for r in range(4):
        for c in range(6):
            x0, y0 = 40 + c * PERIOD[0], 40 + r * PERIOD[1]
            x1, y1 = x0 + 50, y0 + 70
            quads.append([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            img[int(y0) - 4 : int(y1) + 4, int(x0) - 4 : int(x1) + 4] = 90  # frame
            img[int(y0) : int(y1), int(x0) : int(x1)] = 40
            m = int(y0) + int(rng.integers(15, 55))  # a transom at a window-specific height
            img[m - 2 : m + 2, int(x0) : int(x1)] = 90
    img[400:510, 290:350] = 60  # a door below the grid: the facade is not purely periodic
    if night:
        lit = rng.random(len(quads)) < 0.7
        img = 0.25 * img
        for q, on in zip(quads, lit):
            if on:
                (x0, y0), (x1, y1) = q[0], q[2]
                img[int(y0) : int(y1), int(x0) : int(x1)] = (
                    230 - 0.5 * img[int(y0) : int(y1), int(x0) : int(x1)]
                )
        img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), np.array(quads, np.float64)


@pytest.fixture(scope="module")
def facade_pair() -> dict:
    """Day image 0, night image 1 of one facade under two perspective views, and H (0 -> 1)."""
    rng = np.random.default_rng(3)
    day, quads = _facade(rng, False)
    night, _ = _facade(np.random.default_rng(3), True)  # same windows, other light
    src = np.array([[0, 0], [640, 0], [640, 520], [0, 520]], np.float32)
    G0 = cv2.getPerspectiveTransform(src, np.float32([[60, 40], [700, 70], [690, 560], [50, 540]]))
    G1 = cv2.getPerspectiveTransform(src, np.float32([[90, 60], [680, 30], [700, 580], [80, 530]]))
    img0 = cv2.warpPerspective(day, G0, (760, 620))
    img1 = cv2.warpPerspective(night, G1, (760, 620))
    q0 = project(G0, quads.reshape(-1, 2))[0].reshape(-1, 4, 2)
    q1 = project(G1, quads.reshape(-1, 2))[0].reshape(-1, 4, 2)
    H = G1 @ np.linalg.inv(G0)
    return {"img0": img0, "img1": img1, "H": H / H[2, 2], "q0": q0, "q1": q1, "G1": G1}


def _conf(**kw) -> dict:
    return {**OGuL.default_conf, **kw}


def _period_shift(pair: dict) -> np.ndarray:
    """H moved by one window period along the facade rows, in image 1."""
    c = pair["q1"].mean(1)
    return _translation(c[1] - c[0]) @ pair["H"]


def test_image_evidence_prefers_the_true_homography_over_one_window_shift(facade_pair):
    p = facade_pair
    ev0, ev1 = image_evidence(p["img0"], 0.5), image_evidence(p["img1"], 0.5)
    hull = convex_hull(p["q0"][[7, 8, 13, 14]].reshape(-1, 2))  # four windows in the middle
    Hs = np.stack([p["H"], _period_shift(p)])
    empty = np.zeros((0, 2))
    out = score_candidates(
        Hs, [hull, hull], [np.array([7, 8, 13, 14])] * 2, p["q1"], empty, empty,
        np.zeros((0, 0)), _conf(), ev0, ev1,
    )  # fmt: skip
    assert np.isnan(out["z_feat"]).all()  # no keypoints: image evidence only
    assert out["z_img"][0] > out["z_img"][1] + 1.0
    assert out["per_img"][0] > 0 > out["per_img"][1]  # H beats its period shifts, the shift not
    assert out["verified"].tolist() == [True, False]


def test_skipped_homographies_are_unscored_and_leave_the_others_scores_unchanged(facade_pair):
    """``skip`` (the vetoed candidates): NaN and not verified, and every other homography gets
    the very scores of a call without it (its null shifts are its own draw)."""
    p = facade_pair
    ev0, ev1 = image_evidence(p["img0"], 0.5), image_evidence(p["img1"], 0.5)
    rng = np.random.default_rng(0)
    kp0 = rng.uniform([60, 40], [700, 560], (600, 2))
    kp1 = project(p["H"], kp0)[0] + rng.normal(0, 0.5, (600, 2))
    sim = rng.uniform(-0.2, 0.5, (600, 600)).astype(np.float32)
    sim[np.arange(600), np.arange(600)] = 0.9
    hull = convex_hull(p["q0"][[7, 8, 13, 14]].reshape(-1, 2))
    Hs = np.stack([p["H"], _period_shift(p), p["H"]])
    args = (Hs, [hull] * 3, [np.array([7, 8, 13, 14])] * 3, p["q1"], kp0, kp1, sim, _conf())
    full = score_candidates(*args, ev0, ev1)
    assert np.isfinite(full["z_feat"]).all() and np.isfinite(full["z_img"]).all()
    for skip in ([True, False, False], [False, True, False]):
        out = score_candidates(*args, ev0, ev1, np.array(skip))
        keep = ~np.array(skip)
        for k in ("z_feat", "z_img", "per_feat", "per_img", "score"):
            assert np.isnan(out[k][~keep]).all()
            np.testing.assert_array_equal(out[k][keep], full[k][keep])
        assert not out["verified"][~keep].any()
        assert (out["verified"][keep] == full["verified"][keep]).all()


def test_zero_shift_score_is_the_unshifted_score_kept_from_verification(facade_pair, monkeypatch):
    from ogul_hloc.ogul import verify

    p = facade_pair
    ev0, ev1 = image_evidence(p["img0"], 0.5), image_evidence(p["img1"], 0.5)
    hull = convex_hull(p["q0"][[7, 8, 13, 14]].reshape(-1, 2))
    poly = dilated_polygon(hull, *(_conf()[k] for k in ("support_margin", "support_margin_px")))
    Hs = np.stack([p["H"], _period_shift(p)])
    alone = [orientation_scores(ev0, ev1, H, poly, np.zeros((1, 2)))[0] for H in Hs]
    assert np.isfinite(alone).all() and alone[0] != alone[1]
    empty = np.zeros((0, 2))
    score_candidates(
        Hs, [hull, hull], [np.array([7, 8, 13, 14])] * 2, p["q1"], empty, empty,
        np.zeros((0, 0)), _conf(), ev0, ev1,
    )  # fmt: skip
    calls = []
    monkeypatch.setattr(verify, "orientation_scores", lambda *a: calls.append(a) or [np.nan])
    # the same numbers as alone, bit for bit, from the verification's multi-shift calls
    assert [verify.zero_shift_score(ev0, ev1, H, poly) for H in Hs] == alone and not calls
    # other evidence objects (even of the same images), or another H, are computed again
    ev0b = image_evidence(p["img0"], 0.5)
    assert np.isnan(verify.zero_shift_score(ev0b, ev1, Hs[0], poly)) and len(calls) == 1
    assert np.isnan(verify.zero_shift_score(ev0, ev1, Hs[0] * 1.0001, poly)) and len(calls) == 2


def test_feature_evidence_rejects_a_one_window_shift():
    s = make_facade_pair(2, grid=(4, 6), n_points=2000, n_clutter=500, desc_noise1=3.0)
    sim = similarity_matrix(torch.from_numpy(s["desc0"]), torch.from_numpy(s["desc1"])).numpy()
    q0, q1 = s["objects0"]["boxes"].astype(np.float64), s["objects1"]["boxes"].astype(np.float64)
    b0, b1 = s["box_gt"][:, 0], s["box_gt"][:, 1]
    c1 = q1[b1].mean(1)  # window centres in image 1, GT order: row-major 4x6 grid
    Hs = np.stack([s["H"], _translation(c1[1] - c1[0]) @ s["H"]])
    hull = convex_hull(q0[b0].reshape(-1, 2))
    out = score_candidates(Hs, [hull, hull], [b1, b1], q1, s["kp0"], s["kp1"], sim, _conf())
    assert out["z_feat"][0] > 5 and out["z_feat"][1] < 2
    assert out["verified"].tolist() == [True, False]


@pytest.mark.parametrize("aligner", ["ecc", "opencv-ecc"])
def test_ecc_refinement_reduces_the_error_of_a_perturbed_homography(facade_pair, aligner):
    p = facade_pair
    ev0, ev1 = image_evidence(p["img0"], 0.5), image_evidence(p["img1"], 0.5)
    hull = convex_hull(p["q0"][[7, 8, 9, 13, 14, 15]].reshape(-1, 2))
    poly = dilated_polygon(hull, 0.25, 10.0)
    rng = np.random.default_rng(0)
    conf = _conf(**{**REFINE_DEFAULTS, "refine": aligner})
    errs = []
    for _ in range(3):  # the box corners moved by up to 4 px: a detector's box fit
        noisy = p["q1"][[7, 8, 9, 13, 14, 15]] + rng.uniform(-4, 4, (6, 4, 2))
        H0 = cv2.findHomography(
            p["q0"][[7, 8, 9, 13, 14, 15]].reshape(-1, 2), noisy.reshape(-1, 2)
        )[0]
        H1, ok = refine_homography(ev0, ev1, H0, poly, conf)
        errs.append((corner_error(H0, p["H"], hull), corner_error(H1, p["H"], hull), ok))
    for before, after, ok in errs:
        assert ok and after < 0.5 * before and after < 1.5
    # without images nothing is refined
    assert refine_homography(None, None, p["H"], poly, conf) == (p["H"], False)


def test_refined_radius_narrows_where_ecc_correlates_well(facade_pair):
    """ECC's final correlation falls with the pair's difficulty, the refined H's error rises with
    it, and with ``refined_radius_rho`` the radius follows: narrow by day, wide by night."""
    p = facade_pair
    day, _ = _facade(np.random.default_rng(3), False)
    day1 = cv2.warpPerspective(day, p["G1"], (760, 620))
    noise = np.random.default_rng(1).normal(0, 30, day1.shape)
    night1 = np.clip(p["img1"] + noise, 0, 255).astype(np.uint8)  # a noisy night shot
    idx = [7, 8, 9, 13, 14, 15]
    hull = convex_hull(p["q0"][idx].reshape(-1, 2))
    noisy = p["q1"][idx] + np.random.default_rng(0).uniform(-4, 4, (6, 4, 2))
    H0 = cv2.findHomography(p["q0"][idx].reshape(-1, 2), noisy.reshape(-1, 2))[0]
    band = {"refined_radius_rho": [0.25, 0.5], "refined_radius_min": 2.0, "r_search_refined": 5.0}
    conf = _conf(**{**REFINE_DEFAULTS, **band})
    out = {}
    for name, img1 in (("day", day1), ("night", night1)):
        ev = PairEvidence((p["img0"], img1), 0.5)
        stats: dict = {}
        H1, ok = refine_homography(*ev.get(), H0, dilated_polygon(hull, 0.25, 10.0), conf, stats)
        Hs, radius, refined = refine_kept(H0[None], [hull], np.array([True]), conf, ev)
        assert ok and refined.tolist() == [1] and np.allclose(Hs[0], H1)
        out[name] = (stats["rho"], corner_error(H1, p["H"], hull), float(radius[0]))
    (rho_d, err_d, r_d), (rho_n, err_n, r_n) = out["day"], out["night"]
    assert rho_d > 0.9 and rho_n < 0.3 and err_d < err_n
    assert r_d == 2.0 and 4.5 < r_n <= 5.0
    # off (the default), every refined homography keeps r_search_refined
    off = _conf(**{**REFINE_DEFAULTS, **band, "refined_radius_rho": None})
    assert refine_kept(H0[None], [hull], np.array([True]), off, ev)[1].tolist() == [5.0]
    assert [refined_radius(r, conf) for r in (None, 0.1, 0.375, 0.9)] == [5.0, 5.0, 3.5, 2.0]


def test_ecc_align_recovers_a_known_homography_across_a_contrast_change():
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.random((200, 240), dtype=np.float32), (0, 0), 2.5)
    image = 255 * (noise - noise.min()) / np.ptp(noise)
    H = np.array([[1.03, 0.02, 4.0], [-0.015, 0.98, -3.0], [1e-4, -5e-5, 1.0]])  # template to image
    # the template: the image seen through H, darker, contrast reversed, with noise
    template = 200 - 0.6 * cv2.warpPerspective(
        image, H, (240, 200), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    template += rng.normal(0, 2, template.shape).astype(np.float32)
    mask = np.zeros(image.shape, np.uint8)
    mask[30:-30, 30:-30] = 1
    start = _translation([2.5, -2.0]) @ H  # 3 px off
    pts = np.array([[40.0, 40], [200, 40], [200, 160], [40, 160]])

    def err(W):
        return np.abs(cv2.perspectiveTransform(pts[None], W)[0] - cv2.perspectiveTransform(
            pts[None], H)[0]).max()  # fmt: skip

    # ECC correlates: a contrast reversal is an anticorrelation it cannot climb, so it diverges
    assert ecc_align(template, image, mask, start) is None
    W = ecc_align(-template, image, mask, start)
    assert err(start) > 2.5 and err(W) < 0.05


def test_contrast_weight_is_the_magnitude_of_the_orientation_field(facade_pair):
    gray = facade_pair["img0"].astype(np.float32)
    w = contrast_weight(gray)
    assert w.dtype == np.float32 and w.shape == gray.shape
    np.testing.assert_allclose(w, np.abs(orientation_field(gray)), atol=1e-6)
    # flat wall: no weight; the weight saturates below 1 on the boxes' edges
    assert w.min() == 0.0 and 0.5 < w.max() < 1.0


def test_unverified_homography_never_replaces_an_nn_match():
    s = make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=3.0)
    data = matcher_data(s)
    nn = NearestNeighbor()(data)["matches0"][0].cpu().numpy()
    has_nn = nn >= 0
    aliked = {k: v for k, v in match_features.confs["ogul-aliked"]["model"].items() if k != "name"}
    for preset in ({}, aliked):
        # nothing can pass: every box homography is unverified
        out = OGuL({**preset, "verify_min_score": 1e9})(data)
        d = out["diagnostics"]
        m0, src = out["matches0"][0].numpy(), d["match_source"]
        assert len(d["candidate_status"]) >= 1
        if preset:  # ogul-aliked: an unverified homography adds nothing
            assert (src != 1).all() and (d["candidate_status"] == 3).all()
        else:
            assert (d["candidate_status"] == STATUS_UNVERIFIED).all() and (src == 1).any()
        assert (m0[has_nn] == nn[has_nn]).all()  # every mutual NN match survives
        assert not np.isin(m0[src == 1], nn[has_nn]).any()  # guided ones use free features
    # a verified one does replace NN matches inside its support (the SIFT order)
    out = OGuL()(data)
    assert (out["diagnostics"]["candidate_status"] == 0).any()
    assert (out["matches0"][0].numpy()[has_nn] != nn[has_nn]).any()


def test_guided_with_trust_orders_verified_first_and_guards_nn_features():
    rng = np.random.default_rng(0)
    kp0 = rng.uniform(0, 500, (300, 2))
    kp1 = kp0 + 0.3
    sim = np.where(np.eye(300) > 0, 0.9, 0.0)
    hull = np.array([[0.0, 0], [500, 0], [500, 500], [0, 500]])
    Hs = np.stack([_translation((0.3, 0.3))] * 2)
    nn = np.where(rng.random(300) < 0.5, np.arange(300), -1)
    out = guided_with_trust(kp0, kp1, sim, Hs, [hull, hull], _conf(), np.array([False, False]),
                            None, None, nn)  # fmt: skip
    assert (out["matches0"][nn >= 0] == -1).all() and (out["matches0"][nn < 0] >= 0).all()
    out = guided_with_trust(kp0, kp1, sim, Hs, [hull, hull], _conf(), np.array([True, False]),
                            None, None, nn)  # fmt: skip
    assert (out["matches0"] == np.arange(300)).all() and (out["homography"] == 0).all()


def _cv2_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two convex quads by OpenCV (an independent implementation)."""
    a32, b32 = a.astype(np.float32), b.astype(np.float32)
    inter, _ = cv2.intersectConvexConvex(a32, b32)
    return inter / (cv2.contourArea(a32) + cv2.contourArea(b32) - inter)


def test_score_hypotheses_finds_every_pair_above_the_threshold_in_order():
    # nested and overlapping boxes, a fifth of image 1's left out: every pair with IoU > 0.5
    # (brute force, OpenCV's IoU) is found with its IoU, by hypothesis, then box0, then box1
    rng = np.random.default_rng(1)
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    q1 = rng.uniform(0, 400, (120, 1, 2)) + rng.uniform(5, 25, (120, 1, 1)) * s
    q1 = np.concatenate([q1, q1[:20] * 0.98 + 4])
    q0 = q1 + rng.normal(0, 2, q1.shape)
    H = np.stack([_translation(rng.normal(0, 3, 2)) for _ in range(30)])
    v0, v1 = is_valid_quad(q0), is_valid_quad(q1) & (rng.random(len(q1)) > 0.2)
    hyp, i0, i1, iou = score_hypotheses(H, q0, q1, 0.5, v0, v1)
    want = {}
    for h in range(len(H)):
        pq, _ = project(H[h], q0)
        for a in np.nonzero(v0)[0]:
            for b in np.nonzero(v1)[0]:
                if np.abs(pq[a].mean(0) - q1[b].mean(0)).max() < 40:
                    want[(h, a, b)] = _cv2_iou(pq[a], q1[b])
    got = list(zip(hyp.tolist(), i0.tolist(), i1.tolist()))
    assert got == sorted(got) and len(set(got)) == len(got)
    found = {k: v for k, v in want.items() if v > 0.5 + 1e-5}
    assert len(found) > 100 and set(found) <= set(got)
    assert all(want[k] > 0.5 - 1e-5 and abs(want[k] - v) < 1e-5 for k, v in zip(got, iou))
    index = BoxIndex(q1, is_valid_quad(q1))  # a shared index, the used boxes left out by v1
    same = score_hypotheses(H, q0, q1, 0.5, v0, v1, index1=index)
    assert all(np.array_equal(x, y) for x, y in zip(same, (hyp, i0, i1, iou)))


def test_box_index_lookup_lists_every_box_under_a_point():
    # stacks of up to 6 boxes over one another: layers beyond the first 3 are added on demand
    rng = np.random.default_rng(2)
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    q = rng.uniform(20, 200, (80, 1, 2)) + rng.uniform(4, 40, (80, 1, 1)) * s
    q = np.concatenate([q, q[:6] * 0 + q[:1], q[7:9] + 1.0])
    valid = np.ones(len(q), bool)
    valid[3] = False
    index = BoxIndex(q, valid, cell=2.0)
    pts = rng.uniform(0, 240, (4000, 2))
    got = index.lookup(np.concatenate([pts, [[np.nan, 5.0], [1e9, 1e9]]]))
    assert index.labels.shape[0] >= 7 and (got[-2:] == -1).all()
    got = got[:-2]
    # signed distance of each point to each box (inside > 0), the boxes being axis-aligned
    lo, hi = q.min(1), q.max(1)
    depth = np.minimum(pts[:, None] - lo[None], hi[None] - pts[:, None]).min(-1)
    for i in range(len(pts)):
        listed = set(got[i][got[i] >= 0].tolist())
        assert set(np.nonzero((depth[i] > 2.5) & valid)[0].tolist()) <= listed  # inside
        assert listed <= set(np.nonzero(depth[i] > -2.5)[0].tolist())  # no box away from it
        assert 3 not in listed


def test_box_index_layers_hold_each_cells_boxes_in_order():
    # the label map against each box drawn alone by OpenCV: a cell's layers list the valid
    # boxes covering it in increasing order, then -1 (stacks of up to 6 boxes, shared edges)
    rng = np.random.default_rng(4)
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    for trial in range(20):
        m = int(rng.integers(5, 60))
        q = rng.uniform(10, 150, (m, 1, 2)) + rng.uniform(2, 30, (m, 1, 1)) * s
        q = q + rng.normal(0, 2, q.shape) * (trial % 2)
        q = np.concatenate([q, q[: m // 3] * 0.97 + 1, q[:2], np.round(q[2:5])])
        valid = rng.random(len(q)) > 0.1
        index = BoxIndex(q, valid, cell=[2.0, 1.5][trial % 2])
        _, h, w = index.labels.shape
        pts = np.round((q - index.origin) / index.cell).astype(np.int32)
        want = [[] for _ in range(h * w)]
        for k in np.nonzero(valid)[0]:
            alone = np.zeros((h, w), np.uint8)
            cv2.fillConvexPoly(alone, pts[k], 1)
            for c in np.flatnonzero(alone):
                want[c].append(k)
        got = index.labels.reshape(len(index.labels), -1).T
        depth = max(3, max(len(x) for x in want))
        assert index.labels.shape[0] == depth
        for c in range(h * w):
            assert got[c].tolist() == want[c] + [-1] * (depth - len(want[c]))


def test_top_k_stable_is_the_stable_sort_with_ties():
    rng = np.random.default_rng(6)
    for trial in range(200):
        m0, m1 = rng.integers(1, 25, 2)
        k = int(rng.integers(1, m1 + 1))
        sim = rng.normal(size=(m0, m1))
        if trial % 2:  # coarse values: ties at and around the k-th value
            sim = np.round(sim, 0)
        if trial % 3 == 2:  # other classes (-inf), NaN (last) and signed zeros
            sim[rng.random(sim.shape) < 0.3] = -np.inf
            sim[rng.random(sim.shape) < 0.1] = np.nan
            sim[rng.random(sim.shape) < 0.1] = -0.0
        want = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        assert np.array_equal(top_k_stable(sim, k), want)


def test_hypothesis_census_on_a_facade_with_known_homography():
    s = make_facade_pair(1, grid=(3, 4), n_points=300, n_clutter=100)
    conf = OGuL().conf
    p0 = s["facade_pts0"]
    p1 = project(s["H"], p0)[0]
    by_support = hypothesis_census(s["objects0"], s["objects1"], np.c_[p0, p1], conf)
    # each of the 12 window pairs gives the facade's homography, supported by all 12 windows
    assert by_support["correct"] == 12 and by_support["max_support_correct"] == 12
    assert by_support["max_support_wrong"] < 12 and by_support["rank_by_support"] == 1

    def ranker(sign):
        return lambda b0s, b1s: sign * np.array([len(b) for b in b0s], np.float64)

    c = hypothesis_census(s["objects0"], s["objects1"], np.c_[p0, p1], conf, ranker(1.0))
    assert c["rank_by_evidence"] == 1 and c["best_evidence_correct"] == 12
    # an evidence that prefers small box sets puts wrong ones first
    c = hypothesis_census(s["objects0"], s["objects1"], np.c_[p0, p1], conf, ranker(-1.0))
    assert c["rank_by_evidence"] > 10 and c["best_evidence_wrong"] > c["best_evidence_correct"]
    # GT moved by 30 px (a third of a window): no homography of these boxes agrees with it
    moved = hypothesis_census(s["objects0"], s["objects1"], np.c_[p0, p1 + [30.0, 0.0]], conf)
    assert moved["correct"] == 0 and moved["rank_by_support"] is None
    assert moved["supported"] == by_support["supported"]
    # an image without boxes: nothing to judge, every field present
    none = hypothesis_census(s["objects0"], empty_objects(64), np.c_[p0, p1], conf, ranker(1.0))
    assert none["plausible"] == none["supported"] == 0
    assert none["rank_by_support"] is None and none["rank_by_evidence"] is None


def test_anchor_pair_ground_truth_and_census():
    """The generated door/sign facade: exact GT box pairs of one class each; on a pair whose
    grid shift out-supports the truth as windows, the door and sign rank the truth first."""
    from ogul_hloc.benchmarks.anchors import anchor_census
    from ogul_hloc.geometry.quads import quad_iou
    from ogul_hloc.synth.facade_pair import make_anchor_pair

    s = make_anchor_pair(4, corner_noise=0.0)
    assert np.bincount(s["classes"]).tolist()[1:] == [1, 1]  # one door, one sign
    g = s["box_gt"]
    q0, q1 = s["objects0"]["boxes"][g[:, 0]], s["objects1"]["boxes"][g[:, 1]]
    pq = project(s["H"], q0.reshape(-1, 2))[0].reshape(-1, 4, 2)
    np.testing.assert_allclose(np.diag(quad_iou(pq, q1)), 1.0, atol=1e-3)
    np.testing.assert_array_equal(
        s["objects0"]["box_class"][g[:, 0]], s["objects1"]["box_class"][g[:, 1]]
    )
    c = anchor_census(1, seed=4, corner_noise=0.0)["counts"]
    assert c["windows_right_supported"] == c["classes_right_supported"] == 1
    assert c["windows_ranked_first"] == 0 and c["classes_ranked_first"] == 1
    assert c["fixed_by_classes"] == 1 and c["broken_by_classes"] == 0
    assert c["windows_match_first_right"] == 0 and c["classes_match_first_right"] == 1


def test_preemptive_scoring_recovers_a_large_facade():
    s = make_facade_pair(1, grid=(8, 12), n_distractors=10, n_points=10, n_clutter=10)
    full = match_boxes(s["objects0"], s["objects1"], {"max_projections": 10**9})
    pre = match_boxes(s["objects0"], s["objects1"], {"max_projections": 2000})
    assert pre.support[0] >= 0.95 * full.support[0] >= 80
    assert corner_error(pre.homographies[0], s["H"], s["facade_pts0"]) < 1.0


def test_a_homography_of_two_box_pairs_needs_the_higher_evidence(monkeypatch):
    """verify_min_score_minimal: a candidate of only min_support (2) box pairs is verified at
    that z, a larger one at verify_min_score; None gives every candidate the same threshold."""
    from ogul_hloc.ogul import candidates
    from ogul_hloc.ogul import verify as verify_module
    from ogul_hloc.ogul.conf import flat_conf
    from ogul_hloc.ogul.object_matching import BoxMatches

    boxes = np.array([[[x, 0.0], [x + 10, 0.0], [x + 10, 20], [x, 20]] for x in range(0, 80, 20)])
    # candidates 0 and 1 of two box pairs, candidate 2 of three; z 3.0, 4.0 and 3.0
    pairs = np.array([[0, 0, 0], [1, 1, 0], [0, 0, 1], [2, 2, 1], [1, 1, 2], [2, 2, 2], [3, 3, 2]])
    cand = BoxMatches(
        homographies=np.repeat(np.eye(3)[None], 3, 0),
        box_pairs=pairs,
        support=np.array([2, 2, 3]),
        vp_used=np.zeros(3, np.uint8),
    )
    obj = {"boxes": boxes}
    kp = np.array([[5.0, 10.0], [25.0, 10.0]])
    sim = torch.zeros(2, 2)
    no_images = candidates.PairEvidence(None, 0.5)
    for z_min, want in ((3.6, [False, True, True]), (None, [True, True, True])):
        # each candidate's feature evidence in turn: z 3.0, 4.0, 3.0, each above its periods
        z = iter([(3.0, 1.0), (4.0, 1.0), (3.0, 1.0)])
        monkeypatch.setattr(verify_module, "_z", lambda values, n_per, z=z: next(z))
        conf = flat_conf({"verify_min_score_minimal": z_min, "nn_check": False})
        chk = candidates.check_candidates(
            cand, obj, obj, kp, kp, sim, conf, no_images, lambda _: None
        )
        np.testing.assert_array_equal(chk.score, [3.0, 4.0, 3.0])
        verified = chk.status == 0
        assert verified.tolist() == want
        # SIFT's unverified: add keeps the weak one, unverified
        assert len(chk.kept_ids) == 3 and chk.trusted.tolist() == want
