"""Tests of the OGuL matcher: box matching, VP refit, guided matching, fallback, degeneracy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ogul_hloc.geometry.quads import is_valid_quad, quad_iou, quads_to_boxes
from ogul_hloc.matchers.nearest_neighbor import NearestNeighbor
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul.homography import (
    corner_error,
    fit_homography,
    homography_from_quads,
    homography_ok,
    project,
)
from ogul_hloc.ogul.object_matching import match_boxes
from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data, recall_precision
from ogul_hloc.utils.io import empty_objects, write_group

torch.set_num_threads(1)


def _data(s: dict, objects: bool = True) -> dict:
    return matcher_data(s, objects)


@pytest.fixture(scope="module")
def night_pair() -> dict:
    return make_facade_pair(1, grid=(3, 4), n_points=1500, n_clutter=1000, desc_noise1=3.0)


def _square(x: float, y: float, s: float) -> np.ndarray:
    return np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], np.float64)


def test_quad_iou_known_values():
    a = _square(0, 0, 2)[None]
    b = _square(1, 1, 2)[None]
    diamond = np.array([[[1, -1], [3, 1], [1, 3], [-1, 1]]], np.float64)  # area 8, contains a
    assert quad_iou(a, b)[0, 0] == pytest.approx(1 / 7)
    assert quad_iou(a, a)[0, 0] == pytest.approx(1.0)
    assert quad_iou(a, a + [10, 0])[0, 0] == 0.0
    assert quad_iou(a, diamond)[0, 0] == pytest.approx(4 / 8)
    flipped = a[:, ::-1]
    assert not is_valid_quad(flipped)[0] and is_valid_quad(a)[0]
    assert quad_iou(flipped, a, valid_only=True)[0, 0] == 0.0
    assert quad_iou(flipped, a)[0, 0] == pytest.approx(1.0)  # orientation-free by default
    assert quad_iou(np.zeros((0, 4, 2)), a).shape == (0, 1)


def test_quad_validity_and_bounds_known_cases():
    sq = _square(2, 3, 4)
    bowtie = sq[[0, 2, 1, 3]]
    concave = sq.copy()
    concave[2] = [3, 4]  # the BR corner pushed inside: a reflex turn
    nan = sq.copy()
    nan[1, 0] = np.nan
    flat = np.array([[0, 0], [1, 0], [2, 0], [1, 1e-9]], np.float64)  # area below min_area
    quads = np.stack([sq, sq[::-1], bowtie, concave, nan, flat, sq + 1e6])
    assert is_valid_quad(quads).tolist() == [True, False, False, False, False, False, True]
    assert is_valid_quad(np.zeros((0, 4, 2))).shape == (0,)
    np.testing.assert_array_equal(quads_to_boxes(sq), [2, 3, 6, 7])
    np.testing.assert_array_equal(
        quads_to_boxes(np.stack([sq, bowtie])[None]), [[[2, 3, 6, 7]] * 2]
    )
    tri = np.array([[0, 0], [5, 1], [2, 4]], np.float64)  # any polygon, not only quads
    np.testing.assert_array_equal(quads_to_boxes(tri), [0, 0, 5, 4])


def test_homography_from_quads_exact_and_degenerate():
    rng = np.random.default_rng(0)
    H = np.array([[1.1, 0.05, 30], [-0.03, 0.95, -12], [2e-4, -1e-4, 1.0]])
    q0 = np.stack([_square(*rng.uniform(0, 500, 2), rng.uniform(20, 80)) for _ in range(6)])
    q1 = project(H, q0.reshape(-1, 2))[0].reshape(6, 4, 2)
    collinear = np.array([[[0, 0], [1, 0], [2, 0], [3, 0]]], np.float64)
    Hs, ok = homography_from_quads(np.concatenate([q0, collinear]), np.concatenate([q1, collinear]))
    assert ok[:6].all() and not ok[6]
    for Hi in Hs[:6]:
        assert corner_error(Hi, H, q0.reshape(-1, 2)) < 1e-6
    # a mirror (corner order reversed) is rejected by the sanity check
    mirror = np.diag([-1.0, 1.0, 1.0])
    assert homography_ok(np.stack([H, mirror]), q0[0]).tolist() == [True, False]


def test_box_matching_recovers_homography():
    s = make_facade_pair(0, corner_noise=1.5, n_distractors=6)
    res = match_boxes(s["objects0"], s["objects1"])
    assert len(res) >= 1
    n_windows = len(s["box_gt"])
    assert res.support[0] >= max(2, int(0.8 * n_windows))
    b0, b1 = res.boxes_of(0)
    gt = dict(map(tuple, s["box_gt"]))
    correct = np.mean([gt.get(int(i)) == int(j) for i, j in zip(b0, b1)])
    assert correct >= 0.95
    assert corner_error(res.homographies[0], s["H"], s["facade_pts0"]) < 2.0
    # boxes of one homography are used once
    assert len(np.unique(res.box_pairs[:, 0])) == len(res.box_pairs)
    assert len(np.unique(res.box_pairs[:, 1])) == len(res.box_pairs)


def test_vp_constraint_improves_accuracy_under_corner_noise():
    # two windows only (the minimal support), noisy corners, accurate VPs
    err_box, err_vp, used = [], [], []
    for seed in range(10):
        s = make_facade_pair(seed, corner_noise=4.0, vp_noise_deg=0.3, grid=(1, 2))
        for vp, errs in ((False, err_box), (True, err_vp)):
            res = match_boxes(s["objects0"], s["objects1"], {"vp_constraint": vp})
            assert len(res) >= 1
            assert vp or not res.vp_used[0]
            used.append(bool(res.vp_used[0]))
            errs.append(corner_error(res.homographies[0], s["H"], s["facade_pts0"]))
    assert sum(used) >= 7  # the VP pairs pass the consistency gate in most pairs
    assert np.median(err_vp) < 0.95 * np.median(err_box)
    assert np.mean(err_vp) <= np.mean(err_box)


def test_vp_fit_handles_vps_at_infinity():
    H = np.array([[1.2, 0.1, 5], [0.0, 0.9, 3], [0.0, 0.0, 1.0]])  # affine: VPs stay at infinity
    p0 = np.concatenate([_square(0, 0, 50), _square(100, 20, 40)])
    p1 = project(H, p0)[0]
    v0 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    v1 = v0 @ H.T
    Hf = fit_homography(p0, p1, vp0=v0, vp1=v1, vp_weight=4.0)
    assert corner_error(Hf, H, p0) < 1e-6


def test_guided_matching_beats_nn_by_night(night_pair):
    s = night_pair
    data = _data(s)
    out = OGuL({"additional_matches": False})(data)
    m0 = out["matches0"][0].numpy()
    rec_g, prec_g = recall_precision(m0, s["gt"])
    rec_nn, _ = recall_precision(NearestNeighbor()(data)["matches0"][0].cpu().numpy(), s["gt"])
    rec_nr, _ = recall_precision(
        NearestNeighbor({"ratio_threshold": 0.9})(data)["matches0"][0].cpu().numpy(), s["gt"]
    )
    assert rec_g > 0.8 and prec_g > 0.7
    assert rec_g > 2 * rec_nn and rec_g > 10 * rec_nr
    src = out["diagnostics"]["match_source"]
    assert ((src == 1) == (m0 >= 0)).all()
    # one-to-one
    assert len(np.unique(m0[m0 >= 0])) == int((m0 >= 0).sum())


def test_additional_matches_only_on_unused_features(night_pair):
    s = night_pair
    out = OGuL({"nn": {"ratio_threshold": 0.95}})(_data(s))
    m0 = out["matches0"][0].numpy()
    src = out["diagnostics"]["match_source"]
    assert (src == 2).any() and (src == 1).any()
    assert ((src > 0) == (m0 >= 0)).all()
    assert len(np.unique(m0[m0 >= 0])) == int((m0 >= 0).sum())
    sc = out["matching_scores0"][0].numpy()
    assert (sc[m0 >= 0] > 0).all() and (sc[m0 < 0] == 0).all()


def test_keep_mutual_nn_keeps_every_mutual_match_and_guided_fills_in(night_pair):
    s = night_pair
    data = _data(s)
    nn = NearestNeighbor()(data)["matches0"][0].cpu().numpy()
    has_nn = nn >= 0
    out = OGuL({"keep_mutual_nn": True})(data)
    m0 = out["matches0"][0].numpy()
    src = out["diagnostics"]["match_source"]
    assert (m0[has_nn] == nn[has_nn]).all()
    # guided matches only where NN had none, and they are mostly right there
    assert (src[has_nn] != 1).all() and (src == 1).sum() > 50
    gt = dict(map(tuple, s["gt"]))
    guided = np.nonzero(src == 1)[0]
    assert np.mean([gt.get(int(i), -2) == m0[i] for i in guided]) > 0.5
    assert len(np.unique(m0[m0 >= 0])) == int((m0 >= 0).sum())
    # the default (SIFT) order replaces mutual NN matches inside the supports
    d0 = OGuL()(data)["matches0"][0].numpy()
    assert (d0[has_nn] != nn[has_nn]).any()
    # keep_mutual_nn acts on its own, without keep_confident_nn
    alone = OGuL({"keep_mutual_nn": True, "keep_confident_nn": False})(data)["matches0"][0]
    assert (alone.numpy() == m0).all()


def test_refinement_on_guided_matches_pays_with_noisy_boxes():
    s = make_facade_pair(0, corner_noise=4.0, desc_noise1=5.0, grid=(2, 3), n_points=1500)
    data = _data(s)
    res = {}
    for refine in (False, True):
        # similarity-only ranking (a distance prior would recover part of the gap by itself)
        conf = {"refine_guided": refine, "r_search": 20, "r_search_refined": 4}
        conf["guided_distance_weight"] = 0.0
        out = OGuL({**conf, "additional_matches": False})(data)
        d = out["diagnostics"]
        res[refine] = recall_precision(out["matches0"][0].numpy(), s["gt"]) + (
            corner_error(d["homographies"][0], s["H"], s["facade_pts0"]),
        )
        assert d["homography_refined"][0] == refine
    assert res[True][0] > res[False][0] + 0.1
    assert res[True][2] < 0.5 * res[False][2]


def _add_twins(data: dict) -> dict:
    """Every 5th keypoint of each image repeated (exact duplicates: tied rows and columns)."""
    for i in (0, 1):
        kp, desc = data[f"keypoints{i}"], data[f"descriptors{i}"]
        data[f"keypoints{i}"] = torch.cat([kp, kp[:, ::5]], 1)
        data[f"descriptors{i}"] = torch.cat([desc, desc[:, :, ::5]], 2)
        data[f"scores{i}"] = torch.ones(1, data[f"keypoints{i}"].shape[1])
    return data


@pytest.mark.parametrize("twins", [False, True])
@pytest.mark.parametrize("n_boxes", [0, 1])
@pytest.mark.parametrize(
    "ratio, fallback, expected",
    [(None, None, None), (0.9, None, 0.9), (None, 0.95, 0.95), (0.8, 0.95, 0.95)],
)
def test_fallback_with_few_boxes_equals_nn(night_pair, n_boxes, ratio, fallback, expected, twins):
    """Without a homography and without the epipolar fallback OGuL is NN, with the fallback
    ratio test when one is set (also with exact duplicate keypoints, whose tied similarities
    both must order alike)."""
    s = night_pair
    data = _data(s)
    if twins:
        _add_twins(data)
    objs = {
        k: (v[:n_boxes] if k != "box_descriptors" else v[:, :n_boxes])
        for k, v in s["objects0"].items()
    }
    objs.update({k: s["objects0"][k] for k in ("vps", "vp_kinds")})
    data["objects0"] = objs
    conf = {"nn": {"ratio_threshold": ratio}, "fallback_ratio_threshold": fallback}
    out = OGuL({**conf, "fallback_epipolar_px": None})(data)
    ref = NearestNeighbor({"ratio_threshold": expected})(data)
    assert torch.equal(out["matches0"], ref["matches0"])
    assert torch.equal(out["matching_scores0"], ref["matching_scores0"])
    assert (out["diagnostics"]["match_source"] == 2 * (ref["matches0"][0].numpy() >= 0)).all()
    assert out["diagnostics"]["homographies"].shape == (0, 3, 3)


def test_kept_nn_matches_are_nns_own_with_twins(night_pair):
    """With homographies, the NN matches OGuL keeps (keep_mutual_nn) are NN-mutual's own, also
    for exact duplicate keypoints: OGuL takes NN's top-2 lists, so ties order alike."""
    data = _add_twins(_data(night_pair))
    out = OGuL({"keep_mutual_nn": True})(data)
    ref = NearestNeighbor({"ratio_threshold": None, "do_mutual_check": True})(data)["matches0"][0]
    assert len(out["diagnostics"]["homographies"]) > 0
    matched = ref >= 0
    assert matched.sum() > 100
    assert torch.equal(out["matches0"][0][matched], ref[matched])


def _check_output(out: dict, n0: int, n1: int) -> None:
    m0 = out["matches0"]
    assert m0.shape == (1, n0) and out["matching_scores0"].shape == (1, n0)
    assert ((m0 >= -1) & (m0 < max(n1, 1))).all()
    assert np.isfinite(out["matching_scores0"].numpy()).all()
    assert out["diagnostics"]["match_source"].shape == (n0,)


def test_degenerate_inputs_do_not_crash(night_pair):
    s = night_pair
    n0, n1 = len(s["kp0"]), len(s["kp1"])
    model = OGuL()
    # identical boxes: every box the same quad
    same = {k: np.array(v) for k, v in s["objects1"].items()}
    same["boxes"] = np.repeat(same["boxes"][:1], len(same["boxes"]), 0)
    out = model({**_data(s), "objects0": same, "objects1": same})
    _check_output(out, n0, n1)
    # NaN box descriptors, NaN local descriptors, and NaN box corners
    nan_obj = {k: np.array(v, dtype=v.dtype) for k, v in s["objects0"].items()}
    nan_obj["box_descriptors"][:] = np.nan
    nan_obj["boxes"][0] = np.nan
    d = _data(s)
    d["descriptors0"] = d["descriptors0"].clone()
    d["descriptors0"][..., :10] = float("nan")
    out = model({**d, "objects0": nan_obj})
    _check_output(out, n0, n1)
    # non-finite keypoints are never guided
    d = _data(s)
    d["keypoints0"] = d["keypoints0"].clone()
    d["keypoints1"] = d["keypoints1"].clone()
    d["keypoints0"][0, :5] = float("nan")
    d["keypoints1"][0, :5] = float("inf")
    out = model(d)
    _check_output(out, n0, n1)
    assert (out["diagnostics"]["match_source"][:5] != 1).all()
    # boxes far outside the image
    far = {k: np.array(v) for k, v in s["objects1"].items()}
    far["boxes"] = far["boxes"] + 1e5
    out = model({**_data(s), "objects1": far})
    _check_output(out, n0, n1)
    assert not (out["diagnostics"]["match_source"] == 1).any()  # nothing projects near kp1
    # zero keypoints on one side
    d = _data(s)
    d["keypoints1"] = torch.zeros(1, 0, 2)
    d["descriptors1"] = torch.zeros(1, 128, 0)
    out = model(d)
    _check_output(out, n0, 0)
    assert (out["matches0"] == -1).all()
    d = _data(s)
    d["keypoints0"] = torch.zeros(1, 0, 2)
    d["descriptors0"] = torch.zeros(1, 128, 0)
    _check_output(model(d), 0, n1)
    # no boxes at all, empty store layout
    out = model({**_data(s), "objects0": empty_objects(64), "objects1": empty_objects(64)})
    _check_output(out, n0, n1)


def test_objects_from_store_and_data_dict_wins(tmp_path, night_pair):
    s = night_pair
    path = tmp_path / "objects.h5"
    write_group(path, "a.png", s["objects0"])
    write_group(path, "b.png", s["objects1"])
    write_group(path, "empty.png", empty_objects(64))
    model = OGuL({"objects": str(path), "refine_guided": False})
    from_store = model(_data(s, objects=False))
    direct = OGuL({"refine_guided": False})(_data(s))
    assert torch.equal(from_store["matches0"], direct["matches0"])
    assert len(from_store["diagnostics"]["homographies"]) >= 1
    # the data dict wins over the store
    d = _data(s, objects=False)
    d["objects0"] = empty_objects(64)
    out = model(d)
    assert len(out["diagnostics"]["homographies"]) == 0
    with pytest.raises(ValueError, match="a.png"):
        OGuL()(_data(s, objects=False))


def test_viz_figures(tmp_path, night_pair):
    from ogul_hloc.ogul.viz import plot_box_matches, plot_matches

    s = night_pair
    out = OGuL()(_data(s))
    d = out["diagnostics"]
    img = np.zeros((768, 1024, 3), np.uint8)
    fig = plot_box_matches(
        img,
        img,
        s["objects0"]["boxes"],
        s["objects1"]["boxes"],
        d["box_pairs"],
        path=tmp_path / "boxes.png",
    )
    assert (tmp_path / "boxes.png").stat().st_size > 0
    assert f"{len(d['box_pairs'])} box pairs" in fig._suptitle.get_text()
    fig = plot_matches(
        img,
        img,
        s["kp0"],
        s["kp1"],
        out["matches0"][0].numpy(),
        color_by=d["match_source"],
        path=tmp_path / "matches.png",
    )
    assert "guided" in fig._suptitle.get_text()
    assert (tmp_path / "matches.png").stat().st_size > 0


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    out = tmp_path_factory.mktemp("city")
    generate_city(out, tiny_conf)
    return City.load(out)


def _city_objects(city, name: str, ids: list[int]) -> dict:
    """GT window quads as boxes, one-hot window-id box descriptors, GT VPs."""
    meta = city.window_meta(name)
    quads = np.asarray(city.windows(name), np.float32).reshape(-1, 4, 2)
    vp = city.vps(name)
    vps = np.array([vp["vertical"]] + list(vp["horizontal"]), np.float64).reshape(-1, 3)
    hor = {p: i + 1 for i, ps in enumerate(vp.get("horizontal_plane_ids", [])) for p in ps}
    desc = np.zeros((len(ids), len(meta)), np.float32)
    box_vps = np.full((len(meta), 2), -1, np.int16)
    for k, m in enumerate(meta):
        desc[ids.index(m["id"]), k] = 1.0
        box_vps[k] = (0, hor.get(m["plane"], -1))
    return {
        "boxes": quads,
        "box_descriptors": desc,
        "vps": vps,
        "vp_kinds": np.array([0] + [1] * (len(vps) - 1), np.int8),
        "box_vps": box_vps,
    }


def _rootsift(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    kps, desc = cv2.SIFT_create(nfeatures=2000, contrastThreshold=0.01).detectAndCompute(gray, None)
    xy = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    if desc is None:
        return xy, np.zeros((128, 0), np.float32)
    desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
    return xy, np.ascontiguousarray(desc.T.astype(np.float32))


def test_guided_matching_on_synthetic_city_night(city):
    night = [n for n in city.names_query if "night" in n]
    pairs = []
    for q in night:
        ids_q = {m["id"] for m in city.window_meta(q)}
        for db in city.names_db:
            common = ids_q & {m["id"] for m in city.window_meta(db)}
            pairs.append((len(common), q, db))
    n_common, q, db = max(pairs)
    if n_common < 3:
        pytest.skip("no night query shares 3 windows with a database image in the tiny city")
    ids = sorted({m["id"] for n in (q, db) for m in city.window_meta(n)})
    kp0, d0 = _rootsift(city.image(q))
    kp1, d1 = _rootsift(city.image(db))
    gt = city.gt_matches(q, db, kp0, kp1)
    assert len(gt) >= 20
    data = {
        "keypoints0": torch.from_numpy(kp0)[None],
        "keypoints1": torch.from_numpy(kp1)[None],
        "descriptors0": torch.from_numpy(d0)[None],
        "descriptors1": torch.from_numpy(d1)[None],
        "objects0": _city_objects(city, q, ids),
        "objects1": _city_objects(city, db, ids),
        "name0": q,
        "name1": db,
    }
    gt_set = set(map(tuple, gt.tolist()))

    def n_true(m0: np.ndarray) -> int:
        return sum((i, int(j)) in gt_set for i, j in enumerate(m0) if j >= 0)

    out = OGuL({"K": 1, "additional_matches": False})(data)
    assert len(out["diagnostics"]["homographies"]) >= 1
    true_guided = n_true(out["matches0"][0].numpy())
    true_nn = n_true(NearestNeighbor({"ratio_threshold": 0.9})(data)["matches0"][0].cpu().numpy())
    assert true_guided >= 5 and true_guided >= 3 * max(true_nn, 1)


def test_local_optimization_keeps_a_dense_facade_in_one_homography():
    s = make_facade_pair(1, grid=(5, 9), n_distractors=5, n_points=10, n_clutter=10)
    gt = dict(map(tuple, s["box_gt"]))
    res = match_boxes(s["objects0"], s["objects1"])
    b0, b1 = res.boxes_of(0)
    assert len(b0) >= 40
    assert np.mean([gt.get(int(i)) == int(j) for i, j in zip(b0, b1)]) == 1.0
    assert corner_error(res.homographies[0], s["H"], s["facade_pts0"]) < 1.0
    # without it, noisy single-window hypotheses split the facade into several homographies
    plain = match_boxes(s["objects0"], s["objects1"], {"lo_iterations": 0})
    assert plain.support[0] < len(b0) and len(plain) > len(res)


def test_guided_mutual_check_raises_precision(night_pair):
    s = night_pair
    res = {}
    for mutual in (False, True):
        conf = {"guided_mutual": mutual, "r_search": 20, "additional_matches": False}
        res[mutual] = recall_precision(OGuL(conf)(_data(s))["matches0"][0].numpy(), s["gt"])
    assert res[True][1] > res[False][1]
    assert res[True][0] > 0.7


def test_sift_default_guides_mutually_and_the_aliked_preset_one_way(night_pair):
    """``matcher: ogul`` runs the mutual guided check (its matches are those of
    ``guided_mutual: true``, and fewer than one-way search gives); ``ogul-aliked`` does not."""
    from ogul_hloc.match_features import build_matcher, confs

    data = _data(night_pair)
    m0 = {k: OGuL({"guided_mutual": k})(data)["matches0"][0].numpy() for k in (False, True)}
    default = OGuL({})(data)["matches0"][0].numpy()
    np.testing.assert_array_equal(default, m0[True])
    assert (m0[True] >= 0).sum() < (m0[False] >= 0).sum()
    aliked = {**confs["ogul-aliked"]["model"]}
    one_way = OGuL({**aliked, "guided_mutual": False})(data)["matches0"][0].numpy()
    preset = build_matcher(confs["ogul-aliked"])(data)["matches0"][0].numpy()
    np.testing.assert_array_equal(preset, one_way)
    mutual = OGuL({**aliked, "guided_mutual": True})(data)["matches0"][0].numpy()
    assert not np.array_equal(preset, mutual)


def test_quad_iou_modes():
    """valid_only zeroes invalid quads only; min_iou skips pairs that cannot reach it."""
    rng = np.random.default_rng(3)
    c = rng.uniform(0, 100, (40, 1, 2))
    base = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * rng.uniform(
        5, 30, (40, 1, 1)
    )
    q = c + base + rng.normal(0, 2, (40, 4, 2))
    q = q[is_valid_quad(q)]
    full = quad_iou(q[:20], q[20:])
    assert (full > 0).any()
    np.testing.assert_array_equal(quad_iou(q[:20], q[20:], valid_only=True), full)
    cut = quad_iou(q[:20], q[20:], min_iou=0.3)
    assert (cut[full > 0.3] == full[full > 0.3]).all() and (cut[full <= 0.3] <= 0.3).all()
    bad = q[:3].copy()
    bad[1] = bad[1][::-1]  # flipped
    bad[2, 0] = np.nan
    iou = quad_iou(bad, q[:3], valid_only=True)
    assert iou[0, 0] == pytest.approx(1.0) and (iou[1:] == 0).all()


def _nn_on_submatrix(sim, used0, used1, ratio, dist, mutual):
    """Reference: NN on the explicit sub-matrix of unused rows and columns."""
    from ogul_hloc.utils.nn import find_nn, mutual_check

    rem0 = torch.from_numpy(np.nonzero(~used0)[0])
    rem1 = torch.from_numpy(np.nonzero(~used1)[0])
    sub = sim[rem0][:, rem1]
    m, s = find_nn(sub, ratio, dist)
    if mutual and sub.numel():
        m = mutual_check(m, find_nn(sub.t(), ratio, dist)[0])
    out = torch.full((sim.shape[0],), -1, dtype=torch.long)
    ok = m >= 0
    out[rem0[ok]] = rem1[m[ok]]
    return out, torch.where(out >= 0, torch.zeros(len(out)).index_put_((rem0,), s), 0.0)


@pytest.mark.parametrize("k", [None, 2, 3, 8])
def test_nn_on_remaining_reusing_full_topk_equals_submatrix_nn(k):
    from ogul_hloc.ogul.guided import nn_on_remaining
    from ogul_hloc.utils.nn import topk_rows_cols

    rng = np.random.default_rng(k or 0)
    for t in range(60):
        n0, n1 = rng.integers(1, 80, 2)
        sim = torch.from_numpy(rng.standard_normal((n0, n1)).astype(np.float32))
        used0, used1 = rng.random(n0) < rng.random(), rng.random(n1) < rng.random()
        args = ([None, 0.8][t % 2], [None, 1.2][(t // 2) % 2], bool((t // 4) % 2))
        ref = _nn_on_submatrix(sim, used0, used1, *args)
        top = None if k is None else topk_rows_cols(sim, k)
        got = nn_on_remaining(sim, used0, used1, *args, top=top)
        assert torch.equal(ref[0], got[0])
        assert torch.allclose(ref[1], got[1])


def test_batched_homography_fit_equals_single_fits():
    from ogul_hloc.ogul.homography import fit_homographies

    rng = np.random.default_rng(3)
    counts = [4, 9, 16]
    p0 = np.zeros((3, 16, 2))
    p1 = np.zeros((3, 16, 2))
    mask = np.zeros((3, 16), bool)
    for b, n in enumerate(counts):
        H = np.eye(3) + rng.normal(0, [[0.1, 0.1, 20], [0.1, 0.1, 20], [1e-4, 1e-4, 0]])
        p0[b, :n] = rng.uniform(0, 500, (n, 2))
        p1[b, :n] = project(H, p0[b, :n])[0] + rng.normal(0, 0.5, (n, 2))
        p0[b, n:] = 1e6  # padding must not count
        mask[b, :n] = True
    H_b, ok = fit_homographies(p0, p1, mask)
    assert ok.all()
    for b, n in enumerate(counts):
        H_s = fit_homography(p0[b, :n], p1[b, :n])
        assert corner_error(H_b[b], H_s, p0[b, :n]) < 1e-6
    _, ok = fit_homographies(p0[:1, :3], p1[:1, :3], mask[:1, :3])
    assert not ok[0]  # fewer than 4 pairs


def test_distance_weight_prefers_the_keypoint_at_the_projection():
    from ogul_hloc.ogul.guided import guided_matching

    rng = np.random.default_rng(0)
    n = 200
    kp0 = rng.uniform(100, 900, (n, 2))
    H = np.array([[1.1, 0.05, 20.0], [-0.02, 0.95, -10.0], [0.0, 0.0, 1.0]])
    true1, _ = project(H, kp0)
    true1 = true1 + rng.normal(0, 0.5, (n, 2))  # the right keypoint: within a pixel
    ang = rng.uniform(0, 2 * np.pi, n)
    decoy1 = true1 + 8.0 * np.stack([np.cos(ang), np.sin(ang)], 1)  # 8 px away, inside r = 10
    kp1 = np.concatenate([true1, decoy1])
    # night-like similarities: the decoy is a little more similar than the right keypoint
    sim = np.full((n, 2 * n), -1.0)
    sim[np.arange(n), np.arange(n)] = 0.80
    sim[np.arange(n), n + np.arange(n)] = 0.85
    hull = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 1000.0]])
    right = {}
    for w in (0.0, 0.3):
        conf = {"r_search": 10.0, "guided_distance_weight": w}
        m0 = guided_matching(kp0, kp1, sim, H[None], [hull], conf)["matches0"]
        assert (m0 >= 0).all()
        right[w] = float(np.mean(m0 == np.arange(n)))
    assert right[0.0] == 0.0 and right[0.3] == 1.0


def _grid_tie_pair(scene: str, perm_seed: int) -> tuple[dict, dict, np.ndarray, np.ndarray]:
    """Two views of a window grid whose truth and its one-column shift tie on windows alone.

    Facade cells are 100 px; windows 50 x 60, a ground-floor door 50 x 60 ("same", with
    windows beside it) or 50 x 80 ("anchor", alone). Image 0 sees columns 0-3, image 1 one more
    ("same": 0-4, 3 rows; "anchor": 1-4, 1 row): the shift by one column then supports as many
    boxes as the truth. Returns objects0, objects1 (boxes in shuffled order), H_true, points.
    """
    rng = np.random.default_rng(perm_seed)
    G0 = np.array([[1.1, 0.05, 60.0], [0.02, 1.05, 40.0], [1e-4, 0.0, 1.0]])
    G1 = np.array([[0.9, -0.04, 30.0], [0.0, 0.95, 70.0], [-1e-4, 2e-5, 1.0]])

    def rect(c: int, r: int, h: float) -> np.ndarray:
        return _square(0, 0, 1) * [50, h] + [100 * c + 25, 100 * r + 20]

    def objects(G: np.ndarray, cols: range) -> dict:
        if scene == "same":  # rows 0, 1 windows; row 2 windows and the door at column 2
            items = [(rect(c, r, 60), 0) for r in (0, 1) for c in cols]
            items += [(rect(c, 2, 60), 1 if c == 2 else 0) for c in cols]
        else:  # one row of windows, the door below column 2
            items = [(rect(c, 0, 60), 0) for c in cols] + [(rect(2, 1, 80), 1)]
        order = rng.permutation(len(items))
        q = np.stack([project(G, items[i][0])[0] for i in order])
        m = len(q)
        return {
            "boxes": q.astype(np.float32),
            "box_descriptors": np.ones((8, m), np.float32),
            "box_class": np.array([items[i][1] for i in order], np.int8),
        }

    cols1 = range(0, 5) if scene == "same" else range(1, 5)
    o0, o1 = objects(G0, range(0, 4)), objects(G1, cols1)
    H = G1 @ np.linalg.inv(G0)
    pts = project(G0, _square(0, 0, 1) * [400, 300])[0]
    return o0, o1, H / H[2, 2], pts


@pytest.mark.parametrize("scene", ["same", "anchor"])
def test_a_door_breaks_the_window_grid_tie(scene, monkeypatch):
    """Where windows alone tie a grid with its one-column shift, the door ranks the truth
    first ("same": by support, the door pairs only with the door; "anchor": supports tie and
    the distinct anchor class breaks it); boxes of different classes are never paired."""
    import ogul_hloc.ogul.object_matching as om

    conf = {"K": 20}
    picked_shift = np.zeros(2, int)  # as windows only, without the tie-break
    for seed in range(6):
        o0, o1, H, pts = _grid_tie_pair(scene, seed)
        res = match_boxes(o0, o1, conf)
        assert corner_error(res.homographies[0], H, pts) < 1e-3, (scene, seed)
        c0, c1 = o0["box_class"][res.box_pairs[:, 0]], o1["box_class"][res.box_pairs[:, 1]]
        np.testing.assert_array_equal(c0, c1)
        assert (c0 == 1).sum() == 1  # the door pairs with the door
        # the tie is real: as windows only, or without the class tie-break, the shift wins
        # on some box orders
        wins = [match_boxes({**o0, "box_class": None}, {**o1, "box_class": None}, conf)]
        with monkeypatch.context() as mp:
            mp.setattr(om, "anchor_classes", lambda hyp, i0, classes, n: np.zeros(n, np.int64))
            wins.append(match_boxes(o0, o1, conf))
        picked_shift += [corner_error(w.homographies[0], H, pts) > 50 for w in wins]
    assert picked_shift[0] >= 1
    if scene == "anchor":  # equal support with classes: the tie-break alone picks the truth
        assert picked_shift[1] >= 1


def test_every_box_a_window_matches_as_before():
    """box_class absent, all windows, or all one other class: the same box matches."""
    for seed, grid in ((0, (4, 6)), (1, (5, 9)), (2, (3, 4))):
        s = make_facade_pair(seed, grid=grid, n_distractors=6)
        ref = match_boxes(s["objects0"], s["objects1"])
        assert len(ref) >= 1
        for c in (0, 2):
            o0 = {**s["objects0"], "box_class": np.full(len(s["objects0"]["boxes"]), c)}
            o1 = {**s["objects1"], "box_class": np.full(len(s["objects1"]["boxes"]), c)}
            res = match_boxes(o0, o1)
            np.testing.assert_array_equal(res.box_pairs, ref.box_pairs)
            np.testing.assert_array_equal(res.homographies, ref.homographies)


def test_a_vetoed_homography_frees_its_boxes_for_the_truth():
    """On a window grid whose one-column shift ties with the truth and wins, a veto inside box
    matching (``veto``: here an oracle of the true H) frees the shift's boxes, and the next
    round finds the truth; without it, the shift has taken every box and the truth is lost."""
    conf = {"K": 20}
    for seed in range(4):
        o0, o1, H, pts = _grid_tie_pair("same", seed)
        o0, o1 = {**o0, "box_class": None}, {**o1, "box_class": None}
        asked: list[float] = []

        def veto(H_fit, b0, H=H, pts=pts, asked=asked) -> bool:
            asked.append(corner_error(H_fit, H, pts))
            return asked[-1] > 50

        plain = match_boxes(o0, o1, conf)
        assert [corner_error(h, H, pts) > 50 for h in plain.homographies] == [True]
        res = match_boxes(o0, o1, conf, veto=veto)
        errors = [corner_error(h, H, pts) for h in res.homographies]
        assert errors[0] > 50 and errors[1] < 1e-3 and asked == errors
        # the truth reuses the vetoed shift's image-0 boxes
        b = res.box_pairs
        assert set(b[b[:, 2] == 1, 0]) == set(b[b[:, 2] == 0, 0])


def _oracle_rank(o0: dict, o1: dict, H: np.ndarray, pts: np.ndarray, sign: float):
    """A ``rank`` callback scoring a box set by its fit's corner error to H (sign 1: the
    closer the better; -1: the farther)."""
    q0 = np.asarray(o0["boxes"], np.float64).reshape(-1, 4, 2)
    q1 = np.asarray(o1["boxes"], np.float64).reshape(-1, 4, 2)

    def rank(b0s, b1s):
        fits = [
            fit_homography(q0[b0].reshape(-1, 2), q1[b1].reshape(-1, 2)) for b0, b1 in zip(b0s, b1s)
        ]
        return np.array([-sign * corner_error(G, H, pts) for G in fits])

    return rank


def test_evidence_breaks_only_the_ties_of_support():
    """``rank_by_evidence: ties``: on the grid tie the evidence picks between the truth and
    its shift (either way, as the evidence says), while on a facade whose truth has the larger
    support an adversarial evidence cannot override it, as evidence first (True) does."""
    ties = {"K": 20, "rank_by_evidence": "ties"}
    for seed in range(3):
        o0, o1, H, pts = _grid_tie_pair("same", seed)
        o0, o1 = {**o0, "box_class": None}, {**o1, "box_class": None}
        assert corner_error(match_boxes(o0, o1, {"K": 20}).homographies[0], H, pts) > 50
        good = match_boxes(o0, o1, ties, _oracle_rank(o0, o1, H, pts, 1.0))
        bad = match_boxes(o0, o1, ties, _oracle_rank(o0, o1, H, pts, -1.0))
        assert corner_error(good.homographies[0], H, pts) < 1e-3
        assert corner_error(bad.homographies[0], H, pts) > 50
    for seed in range(3):
        s = make_facade_pair(seed, grid=(4, 6), n_distractors=6)
        pts = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], np.float64)
        o0, o1 = s["objects0"], s["objects1"]
        adversary = _oracle_rank(o0, o1, s["H"], pts, -1.0)
        res = match_boxes(o0, o1, {"rank_by_evidence": "ties"}, adversary)
        assert corner_error(res.homographies[0], s["H"], pts) < 5
        first = match_boxes(o0, o1, {"rank_by_evidence": True}, adversary)
        assert corner_error(first.homographies[0], s["H"], pts) > 50
