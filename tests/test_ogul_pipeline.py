"""OGuL through the hloc-style stages: object store -> match_features -> hloc readers; and the
benchmark command lines keep their contracts (flags, method names, JSON layout)."""

from __future__ import annotations

import copy
import json

import cv2
import h5py
import numpy as np
import pytest

from ogul_hloc import detect_objects, extract_features, match_features
from ogul_hloc.benchmarks import speed, wxbs
from ogul_hloc.cli import main as cli_main
from ogul_hloc.detection.detector import load_window_detector
from ogul_hloc.methods import method_conf
from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.utils.io import read_objects
from ogul_hloc.utils.parsers import write_pairs

from .test_io import hloc_style_get_matches


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    out = tmp_path_factory.mktemp("ogul_city")
    generate_city(out, {**copy.deepcopy(tiny_conf), "seed": 5, "width": 480, "height": 360})
    return City.load(out)


def test_ogul_matches_are_read_by_hloc_readers(city, tmp_path):
    db, night = city.names_db[0], [n for n in city.names_query if "night" in n][0]
    names = [db, night]
    images = city.root / "images"
    feats = extract_features.main(
        extract_features.confs["sift"], images, image_list=names, feature_path=tmp_path / "f.h5"
    )
    objects = detect_objects.main(
        detect_objects.confs["windownet-raw"],
        images,
        image_list=names,
        objects_path=tmp_path / "objects.h5",
    )
    # the store records the detector's effective operating point
    det_attrs = json.loads(read_objects(objects, db)["attrs"]["detector"])
    thr = load_window_detector().score_threshold
    assert det_attrs["score_threshold"] == pytest.approx(thr) and "flip_scales" in det_attrs
    conf = copy.deepcopy(match_features.confs["ogul"])
    conf["model"]["objects"] = str(objects)
    pairs = write_pairs(tmp_path / "pairs.txt", [(night, db), (db, db)])
    mp = match_features.main(conf, pairs, feats, matches=tmp_path / "m.h5")
    m = hloc_style_get_matches(mp, db, night)
    assert m.ndim == 2 and m.shape[1] == 2
    with h5py.File(mp) as f:
        key = f"{night.replace('/', '-')}/{db.replace('/', '-')}"
        grp = f[key]
        assert grp["matches0"].dtype == np.int32
        assert "matching_scores0" in grp
        assert "ogul_match_source" in grp and "ogul_homographies" in grp
        assert grp["ogul_match_source"].shape == grp["matches0"].shape
        # every candidate homography, kept or not, with its verification score
        n_cand = len(grp["ogul_candidate_status"])
        assert grp["ogul_homography_score"].shape == (n_cand,)
        assert grp["ogul_candidate_homographies"].shape == (n_cand, 3, 3)
        # a self pair: the identity must be recovered for most keypoints
        self_m0 = f[f"{db.replace('/', '-')}/{db.replace('/', '-')}"]["matches0"][()]
    assert np.mean(self_m0 == np.arange(len(self_m0))) > 0.9


def make_wxbs_folder(city, root, n=2):
    """A WxBS-layout folder from the city: night query vs its db image, GT correspondences."""
    made = []
    nights = [q for q in city.names_query if "night" in q][:n]
    for i, q in enumerate(nights):
        ref = city.images[q]["ref_db"] if "ref_db" in city.images[q] else city.names_db[0]
        scene = root / "WGLBS" / f"synth{i}"
        scene.mkdir(parents=True)
        for name, stem in ((ref, "01"), (q, "02")):
            cv2.imwrite(
                str(scene / f"{stem}.png"), cv2.cvtColor(city.image(name), cv2.COLOR_RGB2BGR)
            )
        h, w = city.depth(ref).shape
        gy, gx = np.mgrid[10:h:25, 10:w:25]
        xy = np.stack([gx.ravel(), gy.ravel()], 1).astype(float)
        X, valid = city.backproject(ref, xy)
        xy1, z = city.project(q, np.where(valid[:, None], X, 0))
        ok = valid & (z > 0) & (xy1[:, 0] >= 0) & (xy1[:, 0] < w) & (xy1[:, 1] >= 0)
        ok &= xy1[:, 1] < h
        np.savetxt(scene / "corrs.txt", np.c_[xy[ok], xy1[ok]])
        made.append(f"WGLBS/synth{i}")
    return made


def test_wxbs_benchmark_contract(city, tmp_path):
    root = tmp_path / "wxbs"
    pairs = make_wxbs_folder(city, root)
    out = tmp_path / "res.json"
    rc = cli_main(
        [
            "benchmark",
            "wxbs",
            "--root",
            str(root),
            "--out",
            str(out),
            "--methods",
            "sift+nn-mutual,sift+ogul-rawdesc",
            "--work-dir",
            str(tmp_path / "work"),
            "--diagnose",
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["thresholds"] == list(range(20)) and res["ransac_states"] == 5
    assert set(res["methods"]) == {"sift+nn-mutual", "sift+ogul-rawdesc"}
    for method in res["methods"].values():
        assert set(method["pairs"]) == set(pairs)
        for p in method["pairs"].values():
            assert len(p["recall"]) == 20 and p["recall"] == sorted(p["recall"])
            assert isinstance(p["num_matches"], int) and p["match_time_s"] >= 0
            # the mean over the 5 RANSAC states, its spread and each state's recall
            assert len(p["recall_states"]) == 5 and len(p["recall_std"]) == 20
            assert np.allclose(np.mean(p["recall_states"], 0), p["recall"])
    # --diagnose: every candidate homography of the OGuL method, judged on the GT inside it
    assert all("homographies" not in p for p in res["methods"]["sift+nn-mutual"]["pairs"].values())
    entries = [h for p in res["methods"]["sift+ogul-rawdesc"]["pairs"].values()
               for h in p["homographies"]]  # fmt: skip
    assert entries, "the city's night pairs give box homographies"
    for h in entries:
        assert h["status"] in {"verified", "unverified", "vetoed", "rejected"}
        assert h["support"] >= 2 and h["num_gt"] >= 0 and h["r_search"] > 0
        if h["num_gt"]:
            assert h["correct"] == (h["median_error"] < 10.0)
            assert h["correct_box"] == (h["median_error_box"] < 10.0)
        else:
            assert h["correct"] is None and h["median_error"] is None
    assert any(h["num_gt"] and h["correct"] for h in entries)
    # and the census of every box-pair homography, with the evidence ranks
    census = [p["hypotheses"] for p in res["methods"]["sift+ogul-rawdesc"]["pairs"].values()]
    for c in census:
        assert c["plausible"] == c["single_box"] + c["supported"]
        assert c["correct"] <= c["judged"] <= c["supported"]
        assert (c["rank_by_support"] is None) == (c["correct"] == 0)
        assert (c.get("rank_by_evidence") is None) == (c["correct"] == 0)
    assert any(c["correct"] for c in census)
    # the F-recall of a perfect F is 1 at 1 px: the evaluation itself is right
    from ogul_hloc.utils.geometry import calibration_matrix, fundamental_from_poses

    corrs = wxbs.load_corrs(root / pairs[0] / "corrs.txt")
    q = [n for n in city.names_query if "night" in n][0]
    ref = city.images[q].get("ref_db", city.names_db[0])
    R, t = city.relative_pose(ref, q)
    F = fundamental_from_poses(
        calibration_matrix(city.camera(ref)), calibration_matrix(city.camera(q)), R, t
    )
    assert wxbs.pair_recall(F, corrs)[1] > 0.99


def test_unknown_wxbs_method_is_rejected(tmp_path):
    with pytest.raises(KeyError, match="sift\\+magic"):
        method_conf("sift+magic")
    with pytest.raises(SystemExit):
        wxbs.cli(["--root", str(tmp_path), "--out", str(tmp_path / "o.json"), "--methods", "x"])


def test_speed_benchmark_rows():
    rows = speed.run(kps=(512,), boxes=(10,), repeats=1)
    assert len(rows) == 1 and rows[0]["ratio"] > 0
    # OGuL's stages of that call: every stage timed once, together at most the whole call
    st = rows[0]["stages"]
    # (refinement: timed though there is nothing to refine on; no image stage without images)
    assert set(st) == {
        "similarity",
        "boxes",
        "verification",
        "top-k",
        "refinement",
        "guided",
        "nn",
        "other",
    }
    assert all(v >= 0 for v in st.values()) and sum(st.values()) <= rows[0]["ogul_s"]
    assert st["boxes"] > 0 and st["similarity"] > 0
    assert {"keypoints", "boxes", "nn_s", "ogul_s", "ratio"} <= set(rows[0])
