"""Scene grouping and the committed scene split: disjoint, complete, no scene straddles."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ogul_hloc.detection import scenes as S


def test_lmf_scenes_groups_runs_of_photo_numbers():
    """Gap <= 3 joins, a larger gap or another prefix/letters splits, unnumbered stays alone."""
    stems = ["a__p10", "a__p12", "a__p15", "a__p19", "b__p11", "a__img_13", "c__x"]
    got = S.lmf_scenes(stems)
    assert sorted(got) == sorted(
        [["a__p10", "a__p12", "a__p15"], ["a__p19"], ["b__p11"], ["a__img_13"], ["c__x"]]
    )


def test_split_scenes_keeps_scenes_whole_and_prefers_pool():
    """Every scene lands in one part; test is drawn from the pool first; fractions hold."""
    scenes = [[f"s{i}_{j}" for j in range(1 + i % 3)] for i in range(40)]
    pool = {s for sc in scenes[:3] for s in sc}
    sp = S.split_scenes(scenes, seed=3, test_pool=pool)
    where = {s: k for k, v in sp.items() for s in v}
    assert len(where) == sum(len(sc) for sc in scenes)
    for sc in scenes:
        assert len({where[s] for s in sc}) == 1
    assert pool <= set(sp["test"])
    n_test = len({tuple(sc) for sc in scenes if where[sc[0]] == "test"})
    assert n_test == 6 and len({tuple(sc) for sc in scenes if where[sc[0]] == "val"}) == 4
    assert S.split_scenes(scenes, seed=3, test_pool=pool) == sp


def test_homography_inliers_links_a_warp_not_noise():
    """A textured image and its perspective warp link; an unrelated noise image does not."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (5, 5), 0)
    for _ in range(60):
        x, y = rng.integers(0, 600), rng.integers(0, 440)
        cv2.rectangle(img, (int(x), int(y)), (int(x) + 30, int(y) + 25), int(rng.integers(256)), 2)
    H = np.array([[1.05, 0.03, 12], [-0.02, 0.98, 7], [1e-5, 2e-5, 1]])
    warp = cv2.warpPerspective(img, H, (640, 480))
    other = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (5, 5), 0)
    orb = cv2.ORB_create(nfeatures=2000)
    f = [orb.detectAndCompute(x, None) for x in (img, warp, other)]
    assert S.homography_inliers(f[0], f[1]) >= S.MIN_LINK_INLIERS
    assert S.homography_inliers(f[0], f[2]) < S.MIN_LINK_INLIERS


@pytest.mark.shared
def test_committed_split_disjoint_complete_no_straddle(shared):
    """The committed split covers every image of both sets once and keeps scenes whole."""
    d = json.loads(S.SCENE_SPLIT_PATH.read_text())
    roots = {
        "labelmefacade": shared("data", "labelmefacade"),
        "spb": shared("data", "spb-facades"),
    }
    for ds, root in roots.items():
        parts = d[ds]
        names = [s for k in ("train", "val", "test") for s in parts[k]]
        assert len(names) == len(set(names)), f"{ds}: parts overlap"
        assert sorted(names) == S.image_stems(root / "images"), f"{ds}: not all images covered"
        for k in parts:
            assert parts[k] == sorted(parts[k])
        where = {s: k for k in parts for s in parts[k]}
        if ds == "labelmefacade":
            groups = S.lmf_scenes(S.image_stems(root / "images"))
            for sc in groups:
                assert len({where[s] for s in sc}) == 1, f"scene {sc} straddles"
            n = len(groups)
            n_test = sum(where[sc[0]] == "test" for sc in groups)
            assert abs(n_test - 0.15 * n) <= 0.02 * n
            old = json.loads(S.OLD_LMF_SPLIT_PATH.read_text())
            old_val = {n.rsplit(".", 1)[0] for n in old["val"]}
            wholly = [sc for sc in groups if all(s in old_val for s in sc)]
            assert all(where[sc[0]] == "test" for sc in wholly)
            assert any(S.NIGHT_TAG in s for s in parts["val"])
            assert any(S.NIGHT_TAG in s for s in parts["test"])
        else:
            for a, b, n in d["spb_links"]:
                assert where[a] == where[b] and n >= S.MIN_LINK_INLIERS


def test_unseen_split_is_unseen_by_both_models_and_halved_by_scene(tmp_path):
    """Unseen split: only test images outside both trains, whole scenes, night in both halves;
    the committed file is what the function gives."""
    old = {"train": ["a__p0001.jpg", "b__p0100.jpg", "n_barcelona_spain_night__img_0001.jpg"]}
    (tmp_path / "old.json").write_text(json.dumps(old))
    test = ["a__p0001", "a__p0002", "b__p0200", "b__p0201", "c__p0300", "d__p0400", "e__p0500"]
    test += [f"n_barcelona_spain_night__img_{i:04d}" for i in (1, 2, 50, 90)]
    split = {"labelmefacade": {"train": ["z__p0001"], "val": [], "test": sorted(test)}}
    parts = S.unseen_split(split, tmp_path / "old.json", seed=0)
    got = parts["val"] + parts["test"]
    # a__p0002 shares its test scene with a__p0001 (old train), night img_0002 with img_0001
    seen = {"a__p0001", "a__p0002", "n_barcelona_spain_night__img_0001"}
    assert sorted(got) == sorted(set(test) - seen - {"n_barcelona_spain_night__img_0002"})
    assert len(got) == len(set(got))
    assert ("b__p0200" in parts["val"]) == ("b__p0201" in parts["val"])  # one scene, one half
    assert all(any(S.NIGHT_TAG in s for s in parts[k]) for k in ("val", "test"))
    assert abs(len(parts["val"]) - len(parts["test"])) <= 2
    committed = json.loads(S.UNSEEN_SPLIT_PATH.read_text())["labelmefacade"]
    assert committed == S.unseen_split(S.load_scene_split())
    old_train = {n.rsplit(".", 1)[0] for n in json.loads(S.OLD_LMF_SPLIT_PATH.read_text())["train"]}
    train = set(S.load_scene_split()["labelmefacade"]["train"])
    assert not (set(committed["val"]) | set(committed["test"])) & (old_train | train)
