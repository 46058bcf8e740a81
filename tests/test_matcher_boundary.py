"""The matcher boundary: a matcher states the stores it reads (``store_inputs``) and is found
by conf alone; an object-guided matcher from the tests folder runs through ``pipeline.run``
and ``ogul match``, and the weights of each model are resolved by its own class."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from ogul_hloc import detect_objects, match_features, orchestrate, pipeline
from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.utils.io import get_matches, names_in_store, read_objects
from ogul_hloc.utils.parsers import parse_pairs, write_pairs

from .conftest import run_ogul
from .toy_matchers import BoxGuidedNN

TOY = {"output": "matches-toy", "model": {"name": "tests.toy_matchers"}}
# learning-free boxes at one scale: the object stage in a few seconds
OBJECTS = {
    "preset": "mser-raw",
    "output": "objects-toy",
    "detector": {"name": "mser", "scales": [1.0]},
}


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """The tiny city localized with the toy matcher and MSER boxes (by conf alone)."""
    city_dir = tmp_path_factory.mktemp("toy_city")
    generate_city(city_dir, {**copy.deepcopy(tiny_conf), "seed": 5})
    out = tmp_path_factory.mktemp("toy_out")
    conf = {"features": "sift", "matcher": TOY, "objects": OBJECTS}
    summary = pipeline.run(conf, city_dir, out)
    return City.load(city_dir), out, summary


def stores(out: Path) -> tuple[Path, Path, Path, Path]:
    """Features, objects, db pairs and db matches of the toy run."""
    objects = out / "objects-toy.h5"
    tag = "feats-sift_matches-toy_objects-toy"
    pairs = next(out.glob("pairs-db-poses*.txt"))
    return out / "feats-sift.h5", objects, pairs, out / f"{tag}_db.h5"


def test_dotted_model_name_finds_the_class():
    assert match_features.matcher_class(TOY) is BoxGuidedNN
    named = {"output": "x", "model": {"name": "tests.toy_matchers.BoxGuidedNN"}}
    assert match_features.matcher_class(named) is BoxGuidedNN
    with pytest.raises(ValueError, match="no_such_module"):
        match_features.matcher_class({"output": "x", "model": {"name": "tests.no_such_module"}})
    assert match_features.matcher_class(match_features.confs["NN-mutual"]).store_inputs == ()


def test_store_inputs_decide_the_object_stage_and_the_feeding():
    """A matcher reading objects gets the default object preset; images go only to one that
    declares them, objects to any matcher of a run with an object stage."""
    nn = pipeline.resolve({"features": "sift", "matcher": "NN-mutual"})
    assert nn["objects"] is None
    toy = pipeline.resolve({"features": "sift", "matcher": TOY})
    assert toy["objects"] == detect_objects.confs[orchestrate.DEFAULT_OBJECTS]
    ogul = copy.deepcopy(match_features.confs["ogul"])
    orchestrate.feed_matcher(ogul, Path("o.h5"), Path("imgs"))
    assert ogul["model"] == {"name": "ogul", "objects": "o.h5", "images": "imgs"}
    toy_conf = orchestrate.feed_matcher(copy.deepcopy(TOY), Path("o.h5"), Path("imgs"))
    assert toy_conf["model"] == {"name": "tests.toy_matchers", "objects": "o.h5"}
    with pytest.raises(ValueError, match="reads objects"):
        orchestrate.Stages(toy["features"], TOY, None, "imgs", "out")


def test_weights_are_resolved_by_each_model_class(tmp_path):
    sift = pipeline.resolve({"features": "sift", "weights_dir": str(tmp_path)})["features"]
    assert "weights" not in sift["model"]
    conf = pipeline.resolve(
        {"features": "aliked-n16", "objects": "windownet-aliked", "weights_dir": str(tmp_path)}
    )
    assert conf["features"]["model"]["weights"] == str(tmp_path / "aliked")
    desc = conf["objects"]["descriptor"]
    assert desc["weights"] == str(tmp_path / "aliked" / f"{desc['model_name']}.pth")
    raw = pipeline.resolve({"objects": "windownet-raw", "weights_dir": str(tmp_path)})
    assert raw["objects"]["descriptor"].get("weights") is None  # raw maps take no weights
    own = {"preset": "aliked-n16", "model": {"weights": "mine.pth"}}
    kept = pipeline.resolve({"features": own, "weights_dir": str(tmp_path)})["features"]
    assert kept["model"]["weights"] == "mine.pth"


def in_boxes(kp: np.ndarray, objects: Path, name: str) -> np.ndarray:
    """Whether each keypoint lies in the bounds of a box of the image in the object store."""
    quads = read_objects(objects, name)["boxes"]
    lo, hi = quads.min(1), quads.max(1)
    return np.all((kp[:, None] >= lo) & (kp[:, None] <= hi), -1).any(1)


def test_toy_matcher_through_the_pipeline(toy_run):
    """Its matches are exactly the mutual NN matches whose keypoints lie in boxes of the
    object stage's store, pair for pair: the stage ran and the matcher was fed its store."""
    city, out, summary = toy_run
    feats, objects, pairs, matches = stores(out)
    assert objects.exists() and matches.exists() and summary["all"]["num"] == 4
    nn = match_features.build_matcher(match_features.confs["NN-mutual"])
    cache = match_features.FeatureCache()
    kept = outside = 0
    for a, b in parse_pairs(pairs):
        m0, _, _ = match_features.match_pair(nn, cache, feats, feats, a, b)
        i = np.nonzero(m0 >= 0)[0]
        kp0, kp1 = cache.get(feats, a)["keypoints"], cache.get(feats, b)["keypoints"]
        ok = in_boxes(kp0[i], objects, a) & in_boxes(kp1[m0[i]], objects, b)
        stored = {tuple(m) for m in get_matches(matches, a, b)[0].tolist()}  # either order
        assert stored == set(zip(i[ok].tolist(), m0[i][ok].tolist())), (a, b)
        kept, outside = kept + ok.sum(), outside + (~ok).sum()
    assert kept >= 20 and outside > kept  # the boxes filter: neither all nor none
    assert set(city.names) == names_in_store(objects)  # the object stage saw every image


def test_toy_matcher_through_ogul_match(toy_run, tmp_path):
    """``ogul match --conf FILE`` finds it by conf alone, feeds --objects, and writes the
    pipeline's matches; without --objects it is a one-line error with status 2."""
    _, out, _ = toy_run
    feats, objects, pairs, matches = stores(out)
    conf_file = tmp_path / "toy.yaml"
    conf_file.write_text("output: matches-toy\nmodel:\n  name: tests.toy_matchers\n")
    few = write_pairs(tmp_path / "pairs.txt", parse_pairs(pairs)[:3])
    res = run_ogul(
        "match", "--pairs", few, "--features", feats, "--objects", objects,
        "--conf", conf_file, "--out", tmp_path / "m.h5",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    for a, b in parse_pairs(few):
        np.testing.assert_array_equal(get_matches(tmp_path / "m.h5", a, b)[0],
                                      get_matches(matches, a, b)[0])  # fmt: skip
    res = run_ogul(
        "match", "--pairs", few, "--features", feats, "--conf", conf_file,
        "--out", tmp_path / "m2.h5",
    )  # fmt: skip
    assert res.returncode == 2 and "--objects" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
