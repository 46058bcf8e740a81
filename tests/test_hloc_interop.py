"""Feature files written the way hloc writes them (float16 keypoints, descriptors, scores and
scales; ``image_size``; nested groups named by image path) go into our matchers."""

from __future__ import annotations

import copy

import h5py
import numpy as np
import pycolmap
import pytest

from ogul_hloc import detect_objects, extract_features, match_features
from ogul_hloc.pairs_from_poses import pairs_by_pose
from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.utils.io import get_matches, names_to_pair, read_features
from ogul_hloc.utils.parsers import write_pairs


def write_like_hloc(ours, path, names):
    """hloc's extract_features writer: every float32 array to float16 (as_half, keypoints
    included), ``image_size`` as integers, one group per image name created in one call
    (so '/' nests), the keypoint uncertainty as an attribute."""
    with h5py.File(path, "a", libver="latest") as fd:
        for name in names:
            pred = read_features(ours, name)
            pred = {k: np.asarray(v) for k, v in pred.items()}
            pred["keypoints"] = pred["keypoints"].astype(np.float32)
            pred["image_size"] = pred["image_size"].astype(np.int64)
            for k, v in list(pred.items()):
                if v.dtype in (np.float32, np.float64):
                    pred[k] = v.astype(np.float16)
            grp = fd.create_group(name)
            for k, v in pred.items():
                grp.create_dataset(k, data=v)
            grp["keypoints"].attrs["uncertainty"] = 1.0
    return path


def precision(city, name0, name1, feats, matches, thresh=3.0):
    """Share of matches whose keypoints are within thresh px of the true correspondence."""
    kp0 = read_features(feats, name0)["keypoints"].astype(np.float64)
    kp1 = read_features(feats, name1)["keypoints"].astype(np.float64)
    X, valid = city.backproject(name0, kp0[matches[:, 0]])
    xy, depth = city.project(name1, X)
    err = np.linalg.norm(xy - kp1[matches[:, 1]], axis=1)
    return float(np.mean(valid & (depth > 0) & (err < thresh)))


@pytest.fixture(scope="module")
def hloc_features(tmp_path_factory):
    root = tmp_path_factory.mktemp("interop_city")
    generate_city(root, {**copy.deepcopy(tiny_conf), "seed": 5, "width": 480, "height": 360})
    city = City.load(root)
    ref = pycolmap.Reconstruction(str(root / "sfm_reference"))
    poses = {n: city.pose(n) for n in city.names_query}
    nearest = dict(pairs_by_pose(poses, ref, 1, rotation_threshold=60))
    day = next(n for n in city.names_query if "/day/" in n and n in nearest)
    night = next(n for n in city.names_query if "/night/" in n and n in nearest)
    pairs = [(day, nearest[day]), (night, nearest[night])]  # each with its nearest db camera
    names = list(dict.fromkeys([day, night, nearest[day], nearest[night]]))
    work = tmp_path_factory.mktemp("interop")
    ours = extract_features.main(
        extract_features.confs["sift"],
        root / "images",
        image_list=names,
        feature_path=work / "ours.h5",
    )
    theirs = write_like_hloc(ours, work / "hloc.h5", names)
    return {"city": city, "names": names, "pairs": pairs, "ours": ours, "hloc": theirs}


def test_hloc_file_is_what_hloc_writes(hloc_features):
    with h5py.File(hloc_features["hloc"]) as f:
        name = hloc_features["pairs"][0][1]
        assert isinstance(f[name.split("/")[0]], h5py.Group)  # 'db/0000.png' nests
        g = f[name]
        for key in ("keypoints", "descriptors", "scores", "scales", "oris"):
            assert g[key].dtype == np.float16, key
        assert g["image_size"].dtype.kind == "i"
        assert g["keypoints"].attrs["uncertainty"] == 1.0


def test_nearest_neighbour_matches_hloc_features_as_ours(hloc_features, tmp_path):
    pairs = write_pairs(tmp_path / "pairs.txt", hloc_features["pairs"])
    conf = match_features.confs["NN-mutual"]
    m_ours = match_features.main(conf, pairs, hloc_features["ours"], matches=tmp_path / "a.h5")
    m_hloc = match_features.main(conf, pairs, hloc_features["hloc"], matches=tmp_path / "b.h5")
    for q, db in hloc_features["pairs"]:
        a, _ = get_matches(m_ours, q, db)
        b, _ = get_matches(m_hloc, q, db)
        assert len(a) > 20
        np.testing.assert_array_equal(a, b)  # same float16 descriptors: same matches
    with h5py.File(m_hloc) as f:
        assert names_to_pair(q, db) in f  # hloc's pair key, '/' in names as '-'


def test_ogul_matches_hloc_features(hloc_features, tmp_path):
    """OGuL with an object store runs on hloc's float16 features, as right as on ours."""
    city = hloc_features["city"]
    objects = detect_objects.main(
        detect_objects.confs["windownet-raw"],
        city.root / "images",
        image_list=hloc_features["names"],
        objects_path=tmp_path / "objects.h5",
    )
    conf = copy.deepcopy(match_features.confs["ogul"])
    conf["model"]["objects"] = str(objects)
    pairs = write_pairs(tmp_path / "pairs.txt", hloc_features["pairs"])
    m_ours = match_features.main(conf, pairs, hloc_features["ours"], matches=tmp_path / "a.h5")
    m_hloc = match_features.main(conf, pairs, hloc_features["hloc"], matches=tmp_path / "b.h5")
    for q, db in hloc_features["pairs"]:
        a, _ = get_matches(m_ours, q, db)
        b, _ = get_matches(m_hloc, q, db)
        assert len(b) > 0.8 * len(a)
        p_ours = precision(city, q, db, hloc_features["ours"], a)
        p_hloc = precision(city, q, db, hloc_features["hloc"], b)
        assert p_hloc >= p_ours - 0.1, (q, p_ours, p_hloc)
    day, db = hloc_features["pairs"][0]
    day_m, _ = get_matches(m_hloc, day, db)
    assert precision(city, day, db, hloc_features["hloc"], day_m) > 0.3
