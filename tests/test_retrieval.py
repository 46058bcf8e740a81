"""Retrieval without weights (vocabulary tree on the database's SIFT) on a generated city,
localization with the retrieved pairs, and the localization logs in hloc's layout."""

from __future__ import annotations

import copy

import numpy as np
import pycolmap
import pytest

from ogul_hloc import (
    evaluate,
    extract_features,
    localize_sfm,
    match_features,
    pairs_from_poses,
    pairs_from_retrieval,
    triangulation,
)
from ogul_hloc.synth import generate_city, tiny_conf
from ogul_hloc.utils.io import StoreError, write_group
from ogul_hloc.utils.parsers import parse_retrieval
from ogul_hloc.viz_localization import (
    plot_localized_query,
    plot_model_with_queries,
    query_inlier_matches,
)

RETRIEVAL_CITY = {
    **copy.deepcopy(tiny_conf),
    "num_db": 16,
    "num_queries_day": 3,
    "num_queries_night": 3,
    "seed": 1,
}


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    root = tmp_path_factory.mktemp("retrieval_city")
    generate_city(root, RETRIEVAL_CITY)
    work = tmp_path_factory.mktemp("retrieval_work")
    feats = extract_features.main(
        extract_features.confs["sift"], root / "images", feature_path=work / "feats-sift.h5"
    )
    ref = pycolmap.Reconstruction(str(root / "sfm_reference"))
    gt_pairs = pairs_from_poses.main(
        ref,
        work / "pairs-q-poses3.txt",
        3,
        query_poses=root / "gt_poses.txt",
        rotation_threshold=60,
    )
    retrieved = pairs_from_retrieval.main(
        feats,
        work / "pairs-q-retrieval5.txt",
        5,
        query_prefix="query/",
        db_prefix="db/",
        index_path=work / "vocab_tree.bin",
    )
    return {"root": root, "work": work, "feats": feats, "ref": ref, "gt": gt_pairs, "q": retrieved}


def test_vocab_tree_retrieves_pose_neighbours_by_day(city):
    """Each day query's top-1 retrieved image is one of its 3 nearest database cameras."""
    retrieved, gt = parse_retrieval(city["q"]), parse_retrieval(city["gt"])
    day = [q for q in gt if "/day/" in q]
    assert len(day) == 3
    for q in day:
        assert len(retrieved[q]) == 5 and all(r.startswith("db/") for r in retrieved[q])
        assert retrieved[q][0] in gt[q], (q, retrieved[q], gt[q])
    recall = pairs_from_retrieval.retrieval_recall(retrieved, gt, ks=(1, 5))
    assert recall["day"]["R@1"] == 1.0 and recall["day"]["num"] == 3
    assert set(recall) == {"all", "day", "night"}


def test_index_is_saved_reused_and_answers_do_not_depend_on_other_queries(city, monkeypatch):
    work = city["work"]
    index = work / "vocab_tree.bin"
    assert index.exists() and (work / "vocab_tree.bin.json").exists()

    def fail(*args, **kwargs):
        raise AssertionError("the saved vocabulary tree was trained again")

    monkeypatch.setattr(pycolmap.VisualIndex, "create", fail)
    query = sorted(parse_retrieval(city["q"]))[0]
    alone = pairs_from_retrieval.main(
        city["feats"],
        work / "pairs-one.txt",
        5,
        query_list=[query],
        db_prefix="db/",
        index_path=index,
    )
    assert parse_retrieval(alone)[query] == parse_retrieval(city["q"])[query]


def test_existing_answers_are_kept_and_anything_else_is_retrieved_again(city, monkeypatch):
    """A pairs file that answers every query is reused (a resumed run and the next method of
    a comparison see the same pairs); other queries, another k or a damaged file are
    retrieved again, as is everything with overwrite."""
    work, feats = city["work"], city["feats"]
    out = work / "pairs-resume.txt"
    kw = {"query_prefix": "query/", "db_prefix": "db/", "index_path": work / "vocab_tree.bin"}
    first = parse_retrieval(pairs_from_retrieval.main(feats, out, 4, **kw))
    calls = []
    real = pairs_from_retrieval.vocab_tree_retrieval
    monkeypatch.setattr(
        pairs_from_retrieval,
        "vocab_tree_retrieval",
        lambda *a, **k: calls.append(a[1]) or real(*a, **k),
    )
    assert parse_retrieval(pairs_from_retrieval.main(feats, out, 4, **kw)) == first
    assert calls == []
    pairs_from_retrieval.main(feats, out, 3, **kw)  # another k
    assert len(calls) == 1 and all(len(v) == 3 for v in parse_retrieval(out).values())
    lines = out.read_text().splitlines()
    out.write_text("\n".join(lines[:-1]) + "\n")  # the last answer cut short
    pairs_from_retrieval.main(feats, out, 3, **kw)
    assert len(calls) == 2 and len(out.read_text().splitlines()) == len(lines)
    pairs_from_retrieval.main(feats, out, 3, overwrite=True, **kw)
    assert len(calls) == 3


def test_database_retrieval_never_pairs_an_image_with_itself(city):
    db = sorted(im.name for im in city["ref"].images.values())
    out = pairs_from_retrieval.main(
        city["feats"],
        city["work"] / "pairs-db-retrieval4.txt",
        4,
        db_model=city["ref"],
        query_list=db,
        index_path=city["work"] / "vocab_tree.bin",
    )
    pairs = parse_retrieval(out)
    assert set(pairs) == set(db)
    assert all(q not in r and len(r) == 4 for q, r in pairs.items())


def test_global_descriptors_in_hloc_layout(tmp_path):
    """A global_descriptor file (hloc's NetVLAD layout) is ranked by cosine similarity."""
    rng = np.random.default_rng(0)
    base = rng.normal(size=(6, 32)).astype(np.float32)
    path = tmp_path / "global.h5"
    for i, v in enumerate(base):
        write_group(path, f"db/{i}.jpg", {"global_descriptor": v})
    # query i is a noisy copy of db i
    for i in (1, 4):
        noisy = base[i] + 0.05 * rng.normal(size=32).astype(np.float32)
        write_group(path, f"query/{i}.jpg", {"global_descriptor": noisy.astype(np.float16)})
    out = pairs_from_retrieval.main(
        path, tmp_path / "pairs.txt", 2, query_prefix="query/", db_prefix="db/"
    )
    got = parse_retrieval(out)
    assert got["query/1.jpg"][0] == "db/1.jpg" and got["query/4.jpg"][0] == "db/4.jpg"
    assert all(len(v) == 2 for v in got.values())


def test_retrieval_of_non_sift_features_names_the_image(tmp_path):
    path = tmp_path / "aliked.h5"
    for name in ("db/a.png", "query/b.png"):
        write_group(
            path,
            name,
            {
                "keypoints": np.zeros((4, 2), np.float32),
                "descriptors": np.zeros((64, 4), np.float32),
                "scales": np.ones(4, np.float32),
                "oris": np.zeros(4, np.float32),
            },
        )
    with pytest.raises(StoreError, match="db/a.png"):
        pairs_from_retrieval.main(
            path, tmp_path / "p.txt", 1, query_prefix="query/", db_prefix="db/"
        )


def test_recall_counts_any_reference_image_in_the_top_k():
    ref = {"query/day/a": ["d1", "d2"], "query/night/b": ["d3"]}
    got = {"query/day/a": ["d5", "d2"], "query/night/b": ["d1", "d2", "d4"]}
    r = pairs_from_retrieval.retrieval_recall(got, ref, ks=(1, 2, 3))
    assert r["day"] == {"R@1": 0.0, "R@2": 1.0, "R@3": 1.0, "num": 1}
    assert r["night"]["R@3"] == 0.0 and r["all"]["R@2"] == 0.5


@pytest.fixture(scope="module")
def matched(city):
    """NN matches of the database and the retrieved pairs, the reference model triangulated."""
    root, work, feats, ref = city["root"], city["work"], city["feats"], city["ref"]
    db_pairs = pairs_from_poses.main(ref, work / "pairs-db.txt", 5, rotation_threshold=60)
    conf = match_features.confs["NN-mutual"]
    m_db = match_features.main(conf, db_pairs, feats, matches=work / "m-db.h5")
    sfm = triangulation.main(work / "sfm", ref, root / "images", db_pairs, feats, m_db)
    m_q = match_features.main(conf, city["q"], feats, matches=work / "m-q.h5")
    return {**city, "sfm": sfm, "m_q": m_q}


@pytest.fixture(scope="module", params=[False, True], ids=["pooled", "consensus"])
def localized(matched, request):
    """The queries localized with retrieved pairs: one PnP on all correspondences pooled
    (hloc's) or the pose most retrieved images agree on (pose_consensus)."""
    m = matched
    results = localize_sfm.main(
        m["sfm"],
        m["root"] / "queries_with_intrinsics.txt",
        m["q"],
        m["feats"],
        m["m_q"],
        m["work"] / f"results-{request.param_index}.txt",
        config={"pose_consensus": request.param},
    )
    return {**m, "results": results, "consensus": request.param}


def test_cli_localize_with_pose_consensus(matched, tmp_path):
    """``ogul localize --pose-consensus`` localizes with the consensus and logs it."""
    from ogul_hloc.cli import main as cli_main

    m, out = matched, tmp_path / "results.txt"
    args = ["localize", "--reference-sfm", str(m["work"] / "sfm"), "--queries"]
    args += [str(m["root"] / "queries_with_intrinsics.txt"), "--retrieval", str(m["q"])]
    args += ["--features", str(m["feats"]), "--matches", str(m["m_q"]), "--results", str(out)]
    assert cli_main([*args, "--pose-consensus"]) == 0
    logs = localize_sfm.read_logs(out)["loc"]
    assert logs and all(lg["pose_consensus"] for lg in logs.values())
    assert any("consensus" in lg["PnP_ret"] for lg in logs.values() if lg["success"])


def test_day_queries_localize_with_retrieved_pairs(localized):
    summary = evaluate.main(localized["results"], localized["root"] / "gt_poses.txt")
    assert summary["day"]["num"] == 3
    assert summary["day"]["recall"][2] >= 2 / 3, summary["per_query"]


def visualize_loc_access(logs: dict, rec: pycolmap.Reconstruction, qname: str) -> dict:
    """What hloc's ``visualization.visualize_loc`` / ``visualize_loc_from_log`` read from a
    query's log, replayed key by key (hloc/visualization.py, cvg/Hierarchical-Localization,
    the version reading ``PnP_ret["inlier_mask"]``); returns, for the database images it
    would draw, their name -> (query keypoints, database keypoints, inlier flags)."""
    assert qname in list(logs["loc"].keys())
    loc = logs["loc"][qname]
    if loc.get("covisibility_clustering", False):
        loc = loc["log_clusters"][loc["best_cluster"] or 0]
    inliers = np.array(loc["PnP_ret"]["inlier_mask"])
    mkp_q = loc["keypoints_query"]
    n = len(loc["db"])
    kp_idxs, kp_to_3D_to_db = loc["keypoint_index_to_db"]
    counts = np.zeros(n)
    dbs_kp_q_db = [[] for _ in range(n)]
    inliers_dbs = [[] for _ in range(n)]
    for i, (inl, (p3D_id, db_idxs)) in enumerate(zip(inliers, kp_to_3D_to_db)):
        track = rec.points3D[p3D_id].track
        track = {el.image_id: el.point2D_idx for el in track.elements}
        for db_idx in db_idxs:
            counts[db_idx] += inl
            kp_db = track[loc["db"][db_idx]]
            dbs_kp_q_db[db_idx].append((i, kp_db))
            inliers_dbs[db_idx].append(inl)
    # hloc shows top_k_db=2 images; it cannot draw an image without correspondences (its
    # np.array([])[:, 0] fails whatever the logs), so ask for at most those with inliers
    top_k_db = min(2, int(np.count_nonzero(counts)))
    top = {}
    for db_idx in np.argsort(-counts)[:top_k_db]:
        db = rec.images[loc["db"][db_idx]]
        db_kp_q_db = np.array(dbs_kp_q_db[db_idx])
        kp_q = mkp_q[db_kp_q_db[:, 0]]
        kp_db = np.array([db.points2D[i].xy for i in db_kp_q_db[:, 1]])
        inliers_db = inliers_dbs[db_idx]
        assert len(kp_q) == len(kp_db) == len(inliers_db)
        assert 0 <= sum(inliers_db) <= len(inliers_db)  # its caption: inliers: sum/len
        top[db.name] = (kp_q, kp_db, np.asarray(inliers_db, bool))
    return top


def test_logs_hold_what_hloc_visualize_loc_reads(localized):
    logs = localize_sfm.read_logs(localized["results"])
    assert set(logs) >= {"features", "matches", "retrieval", "loc"}
    assert logs["retrieval"] == localized["q"]
    rec = localized["sfm"]
    retrieved = parse_retrieval(localized["q"])
    assert set(logs["loc"]) == {q for q in retrieved}
    for qname, loc in logs["loc"].items():
        assert loc["pose_consensus"] is localized["consensus"]
        pnp = loc["PnP_ret"]
        assert {"success", "cam_from_world", "num_inliers", "inlier_mask"} <= set(pnp)
        assert loc["db"] == [rec.find_image_with_name(n).image_id for n in retrieved[qname]]
        n = loc["num_matches"]
        assert len(pnp["inlier_mask"]) == len(loc["keypoints_query"]) == n
        assert len(loc["points3D_ids"]) == len(loc["keypoint_index_to_db"][1]) == n
        assert int(np.sum(pnp["inlier_mask"])) == pnp["num_inliers"]
        assert loc["success"] == pnp["success"]
        top = visualize_loc_access(logs, rec, qname)
        assert all(inl.dtype == bool for _, _, inl in top.values())
        if not loc["success"]:
            continue
        assert top and all(len(kp_q) for kp_q, _, _ in top.values())
        # the logged inliers are the correspondences the logged pose re-projects (the mask is
        # RANSAC's, before refinement moved the pose a little)
        m = np.asarray(pnp["cam_from_world"].matrix())
        X = np.array([rec.points3D[p].xyz for p in loc["points3D_ids"]])
        proj = pnp["camera"].img_from_cam(X @ m[:, :3].T + m[:, 3])
        err = np.linalg.norm(proj - loc["keypoints_query"], axis=1)[pnp["inlier_mask"]]
        assert np.median(err) < 2.0 and np.mean(err < 12.0) > 0.95, (qname, np.median(err))


def test_log_keypoints_match_the_track_keypoints(localized):
    """Our db keypoint per correspondence agrees with the 3D point's track (hloc's way)."""
    logs = localize_sfm.read_logs(localized["results"])
    rec = localized["sfm"]
    for loc in logs["loc"].values():
        ours = {m["name"]: m for m in query_inlier_matches(loc, rec)}
        trimmed = dict(loc)
        trimmed.pop("keypoints_db_index")  # forces the track look-up
        theirs = {m["name"]: m for m in query_inlier_matches(trimmed, rec)}
        assert ours.keys() == theirs.keys()
        for name in ours:
            np.testing.assert_allclose(ours[name]["kp_db"], theirs[name]["kp_db"])
            np.testing.assert_array_equal(ours[name]["inliers"], theirs[name]["inliers"])


def test_pictures_of_localized_queries(localized, tmp_path):
    logs = localize_sfm.read_logs(localized["results"])
    day = next(q for q in logs["loc"] if "/day/" in q and logs["loc"][q]["success"])
    fig = plot_localized_query(
        localized["results"],
        day,
        localized["root"] / "images",
        localized["sfm"],
        path=tmp_path / "query.png",
    )
    assert (tmp_path / "query.png").stat().st_size > 0
    assert len(fig.axes) == 4  # the query beside its two best database images
    fig = plot_model_with_queries(
        localized["sfm"], localized["results"], path=tmp_path / "model.png"
    )
    assert (tmp_path / "model.png").stat().st_size > 0
    assert len(fig.axes) == 2
