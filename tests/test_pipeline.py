"""End to end on the synthetic city: harness validation with exact matches, NN pipeline, CLI."""

from __future__ import annotations

import copy
import json

import numpy as np
import pycolmap
import pytest

from ogul_hloc import (
    evaluate,
    extract_features,
    localize_sfm,
    match_features,
    pairs_from_poses,
    pipeline,
    triangulation,
)
from ogul_hloc.cli import main as cli_main
from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.utils.io import matches_to_matches0, write_group, write_matches
from ogul_hloc.utils.parsers import parse_pairs

SMALL_CITY = {
    **copy.deepcopy(tiny_conf),
    "num_db": 24,
    "num_queries_day": 5,
    "num_queries_night": 5,
    "width": 400,
    "height": 300,
    "seed": 3,
}


@pytest.fixture(scope="module")
def city_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("city")
    generate_city(out, SMALL_CITY)
    return out


@pytest.fixture(scope="module")
def sift_features(city_dir, tmp_path_factory):
    work = tmp_path_factory.mktemp("feats")
    ref = pycolmap.Reconstruction(str(city_dir / "sfm_reference"))
    names = sorted(im.name for im in ref.images.values())
    queries = [
        ln.split()[0] for ln in (city_dir / "queries_with_intrinsics.txt").read_text().splitlines()
    ]
    feats = extract_features.main(
        extract_features.confs["sift"],
        city_dir / "images",
        image_list=names + queries,
        feature_path=work / "feats-sift.h5",
    )
    return work, feats, ref


def project_visible(city, name, X):
    """Pixel positions of 3D points visible in an image (depth-checked against its depth map)."""
    xy, z = city.project(name, X)
    depth = city.depth(name)
    h, w = depth.shape
    ix, iy = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
    inb = (z > 0) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    vis = np.zeros(len(X), bool)
    zi = depth[iy[inb], ix[inb]]
    vis[inb] = np.abs(z[inb] - zi) < 0.01 * zi + 0.02
    return xy, vis


def write_exact_features_and_matches(city, ref, pairs_db, pairs_q, out, noise=0.3, seed=0):
    """Keypoints = projections of surface points sampled from the db images, matches = shared
    points: exact ground truth through the whole harness (features, matches, model, PnP)."""
    rng = np.random.default_rng(seed)
    pts = []
    for name in sorted(im.name for im in ref.images.values()):
        h, w = city.depth(name).shape
        gy, gx = np.mgrid[4:h:14, 4:w:14]
        xy = np.stack([gx.ravel(), gy.ravel()], 1).astype(float) + rng.uniform(-3, 3, (gx.size, 2))
        X, valid = city.backproject(name, xy)
        pts.append(X[valid])
    X = np.concatenate(pts)
    feats, index = out / "feats-exact.h5", {}
    for name in city.names:
        xy, vis = project_visible(city, name, X)
        ids = np.nonzero(vis)[0]
        kp = xy[ids] + rng.normal(0, noise, (len(ids), 2))
        write_group(
            feats,
            name,
            {
                "keypoints": kp.astype(np.float32),
                "descriptors": np.zeros((8, len(ids)), np.float32),
                "image_size": np.array(city.depth(name).shape[::-1]),
            },
        )
        index[name] = ids
    paths = []
    for pairs, tag in ((pairs_db, "db"), (pairs_q, "q")):
        path = out / f"matches-exact-{tag}.h5"
        for a, b in parse_pairs(pairs):
            common, i0, i1 = np.intersect1d(index[a], index[b], return_indices=True)
            m = np.stack([i0, i1], 1)
            m0, s0 = matches_to_matches0(m, np.ones(len(m)), len(index[a]))
            write_matches(path, a, b, m0, s0)
        paths.append(path)
    return feats, paths[0], paths[1]


def test_harness_localizes_with_ground_truth_matches(city_dir, tmp_path):
    """Exact matches through triangulation + PnP must localize ≥ 95% within (0.25 m, 2°)."""
    city = City.load(city_dir)
    ref = pycolmap.Reconstruction(str(city_dir / "sfm_reference"))
    db_pairs = pairs_from_poses.main(ref, tmp_path / "pairs-db.txt", 6, rotation_threshold=60)
    q_pairs = pairs_from_poses.main(
        ref,
        tmp_path / "pairs-q.txt",
        5,
        query_poses=city_dir / "gt_poses.txt",
        rotation_threshold=60,
    )
    feats, db_matches, q_matches = write_exact_features_and_matches(
        city, ref, db_pairs, q_pairs, tmp_path
    )
    sfm = triangulation.main(
        tmp_path / "sfm-gt",
        city_dir / "sfm_reference",
        city_dir / "images",
        db_pairs,
        feats,
        db_matches,
    )
    assert sfm.num_points3D() > 1000
    assert sfm.compute_mean_reprojection_error() < 1.0
    results = localize_sfm.main(
        sfm,
        city_dir / "queries_with_intrinsics.txt",
        q_pairs,
        feats,
        q_matches,
        tmp_path / "results-gt.txt",
    )
    summary = evaluate.main(results, city_dir / "gt_poses.txt")
    assert summary["all"]["num"] == 10
    assert summary["all"]["recall"][0] >= 0.95, summary["per_query"]


def test_nn_pipeline_from_config_dict(city_dir, sift_features, tmp_path):
    """A config dict drives the whole pipeline; NN by day localizes most day queries."""
    work, _, _ = sift_features
    # reuse the extracted features: the stage skips images already in the file
    out = tmp_path / "outputs"
    out.mkdir()
    (out / "feats-sift.h5").symlink_to(work / "feats-sift.h5")
    summary = pipeline.run({"features": "sift", "matcher": "NN-mutual"}, city_dir, out)
    assert summary["day"]["num"] == 5 and summary["night"]["num"] == 5
    assert summary["day"]["recall"][2] >= 0.6, summary["per_query"]
    assert summary["num_points3D"] > 100
    assert (out / "sfm_feats-sift_matches-NN-mutual" / "images.bin").exists()


def test_verbose_reaches_every_colmap_stage(city_dir, sift_features, tmp_path, monkeypatch):
    """conf verbose: triangulation and localization let COLMAP's log through; default quiet."""
    from ogul_hloc import localize_sfm, triangulation
    from ogul_hloc.utils import colmap_output as co

    seen: list[tuple[str, bool]] = []
    for mod in (triangulation, localize_sfm):

        def spy(verbose, _name=mod.__name__):
            seen.append((_name.rsplit(".", 1)[-1], bool(verbose)))
            return co.colmap_output(verbose)

        monkeypatch.setattr(mod, "colmap_output", spy)
    work, _, _ = sift_features
    for verbose in (False, True):
        out = tmp_path / f"outputs-{verbose}"
        out.mkdir()
        (out / "feats-sift.h5").symlink_to(work / "feats-sift.h5")
        conf = {"features": "sift", "matcher": "NN-mutual", "verbose": verbose}
        if not verbose:
            conf.pop("verbose")  # the default
        pipeline.run(conf, city_dir, out)
        stages = {name for name, v in seen if v == verbose}
        assert stages == {"triangulation", "localize_sfm"}, seen
        assert all(v == verbose for _, v in seen), seen
        seen.clear()


def test_pipeline_with_retrieved_query_pairs(city_dir, sift_features, tmp_path):
    """pairs.query = retrieval: queries paired by the vocabulary tree, its recall against the
    pose-based pairs reported, and the queries still localized by day."""
    work, _, _ = sift_features
    out = tmp_path / "outputs"
    out.mkdir()
    (out / "feats-sift.h5").symlink_to(work / "feats-sift.h5")
    conf = {"features": "sift", "matcher": "NN-mutual", "pairs": {"query": "retrieval"}}
    summary = pipeline.run(conf, city_dir, out)
    rec = summary["retrieval_recall"]
    assert rec["day"]["num"] == 5 and rec["night"]["num"] == 5
    assert rec["day"]["R@10"] == 1.0 and rec["day"]["R@5"] >= 0.8, rec
    pairs = parse_pairs(out / "pairs-query-retrieval10-top10.txt")
    assert len(pairs) == 10 * 10 and {q for q, _ in pairs} == set(summary["per_query"])
    assert summary["day"]["recall"][2] >= 0.6, summary["per_query"]
    # retrieved pairs: the pose most retrieved images agree on (pose_consensus: None = auto)
    logs = localize_sfm.read_logs(summary["results"])["loc"]
    assert all(lg["pose_consensus"] for lg in logs.values())
    ok = [lg for lg in logs.values() if lg["success"]]
    assert ok and all(0 <= lg["PnP_ret"]["consensus"]["support"] <= len(lg["db"]) for lg in ok)
    assert max(lg["PnP_ret"]["consensus"]["support"] for lg in ok) >= 2  # images agree by day
    with pytest.raises(ValueError, match="pairs.query"):
        pipeline.run({**conf, "pairs": {"query": "magic"}}, city_dir, out)


def test_reversed_and_duplicate_pairs_are_matched_once(sift_features, tmp_path):
    work, feats, ref = sift_features
    names = sorted(im.name for im in ref.images.values())[:3]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n{names[1]} {names[0]}\n{names[0]} {names[2]}\n")
    mp = match_features.main(
        match_features.confs["NN-ratio"], pairs, feats, matches=tmp_path / "m.h5"
    )
    import h5py

    with h5py.File(mp) as f:
        keys = [f"{a}/{b}" for a in f for b in f[a]]
    assert len(keys) == 2


def test_cli_tiny_demo_writes_results(tmp_path):
    """`ogul demo` runs the whole pipeline and writes the results.json contract."""
    rc = cli_main(["demo", "--out", str(tmp_path), "--city", "tiny", "--methods", "sift+nn-mutual"])
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    m = res["methods"]["sift+nn-mutual"]
    for cond in ("day", "night"):
        assert len(m[cond]["recall"]) == 3
        assert all(0.0 <= r <= 1.0 for r in m[cond]["recall"])
        assert m[cond]["recall"] == sorted(m[cond]["recall"])
    # hloc's layout: the reference model and the query list are where hloc expects them
    assert (tmp_path / "city" / "sfm_reference" / "cameras.bin").exists()
    assert (tmp_path / "city" / "queries_with_intrinsics.txt").exists()


def test_seed_statistics_mean_and_spread():
    """The over-seeds table: mean, std, min and max of each threshold's recall, in percent."""
    from ogul_hloc.demo import format_seed_table, seed_statistics

    def summary(day, night):
        return {"m": {"day": {"recall": day}, "night": {"recall": night}}}

    per_seed = {
        0: summary([0.5, 0.6, 1.0], [0.1, 0.2, 0.3]),
        1: summary([0.7, 0.8, 1.0], [0.3, 0.2, 0.5]),
    }
    st = seed_statistics(per_seed)["m"]
    np.testing.assert_allclose(st["day"]["mean"], [60, 70, 100])
    np.testing.assert_allclose(st["day"]["std"], [10, 10, 0])
    np.testing.assert_allclose(st["night"]["min"], [10, 20, 30])
    np.testing.assert_allclose(st["night"]["max"], [30, 20, 50])
    assert st["night"]["num_seeds"] == 2
    table = format_seed_table(seed_statistics(per_seed), [0, 1])
    assert "[0, 1]" in table and " 60.0 ± 10.0" in table


def test_summarize_states_fractions_means_and_medians():
    """Per query the fraction of RANSAC states within each threshold; per condition each
    state's recall and their mean, and the median of the queries' median errors."""
    from ogul_hloc.evaluate import summarize_states

    s0 = {"day/a": (0.1, 1.0), "day/b": (0.3, 1.0), "night/c": (10.0, 20.0)}
    s1 = {"day/a": (1.0, 1.0), "day/b": (0.2, 1.0), "night/c": (0.1, 0.5)}
    st = summarize_states([s0, s1], [0, 1])
    assert st["seeds"] == [0, 1]
    assert st["per_query"]["day/a"]["fraction"] == [0.5, 0.5, 1.0]
    assert st["per_query"]["day/b"]["fraction"] == [0.5, 1.0, 1.0]
    assert st["per_query"]["night/c"]["fraction"] == [0.5, 0.5, 0.5]
    assert st["per_query"]["day/a"]["median_t"] == pytest.approx(0.55)
    assert st["day"]["recall_states"] == [[0.5, 1.0, 1.0], [0.5, 0.5, 1.0]]
    assert st["day"]["recall"] == [0.5, 0.75, 1.0]
    assert st["night"]["recall"] == [0.5, 0.5, 0.5] and st["night"]["num"] == 1
    assert st["day"]["median_t"] == pytest.approx((0.55 + 0.25) / 2)
