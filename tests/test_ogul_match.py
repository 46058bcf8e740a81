"""Tests of OGuL as a library function (``ogul.match_ogul``) and of its grouped conf."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ogul_hloc import match_features
from ogul_hloc.matchers.ogul import OGuL
from ogul_hloc.ogul import default_conf, flat_conf, match_ogul, resolve_conf
from ogul_hloc.ogul.conf import FLAT_KEYS, GROUPS
from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

from . import ogul_equivalence

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
# the code of the last intended change of OGuL's matches (the epipolar fallback by default;
# before it e633864, refinement by refine.ecc_align): a checkout of it, or else that commit
# extracted from the repository's history
BASE_COMMIT = "a8405f7"
BASE = os.environ.get("OGUL_BASE_CHECKOUT")


def _base_checkout(tmp_path: Path) -> Path:
    """``$OGUL_BASE_CHECKOUT``, or commit BASE_COMMIT extracted with ``git archive``."""
    if BASE:
        return Path(BASE)
    out = tmp_path / "base-checkout"
    out.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", BASE_COMMIT], capture_output=True, timeout=120
    )
    if archive.returncode != 0:
        pytest.skip(f"needs commit {BASE_COMMIT} in the git history (or $OGUL_BASE_CHECKOUT)")
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    return out


def _other(value):
    """A value of a conf key that differs from ``value``."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value + 1
    if isinstance(value, str):
        return value + "-x"
    return 0.5  # None


def test_flat_and_grouped_spellings_give_identical_confs():
    """Every key given flat or in its group resolves to the same conf, changed at that key."""
    assert set(GROUPS) == {
        "boxes", "homography", "verification", "veto", "refinement", "guided", "nn"
    }  # fmt: skip
    base = resolve_conf()
    for key, group in FLAT_KEYS.items():
        value = _other(default_conf[group][key])
        flat, grouped = resolve_conf({key: value}), resolve_conf({group: {key: value}})
        assert flat == grouped, key
        assert flat[group][key] == value
        assert {**flat, group: {**flat[group], key: base[group][key]}} == base
        assert flat_conf({key: value}) == flat_conf(grouped)
        assert OGuL({key: value}).conf == OGuL({group: {key: value}}).conf
    # the flat spelling keeps hloc's NN matcher keys under "nn"; it resolves to the same conf
    aliked = {k: v for k, v in match_features.confs["ogul-aliked"]["model"].items() if k != "name"}
    f = flat_conf(aliked)
    assert f["nn"] == {"ratio_threshold": None, "distance_threshold": None, "do_mutual_check": True}
    assert f["keep_mutual_nn"] and f["unverified"] == "drop" and f["max_scale"] == 8.0
    assert resolve_conf(f) == resolve_conf(aliked) == resolve_conf(resolve_conf(aliked))
    # max_scale / max_condition are defined once, and box matching and guided matching share it
    from ogul_hloc.ogul.guided import GUIDED_DEFAULTS
    from ogul_hloc.ogul.object_matching import BOX_MATCH_DEFAULTS

    assert BOX_MATCH_DEFAULTS["max_scale"] == GUIDED_DEFAULTS["max_scale"] == 8.0
    assert "max_scale" not in {k for g in GROUPS if g != "homography" for k in default_conf[g]}


def test_unknown_conf_keys_are_errors_naming_them():
    with pytest.raises(ValueError, match="'r_serch'"):
        resolve_conf({"r_serch": 5.0})
    with pytest.raises(ValueError, match=r"guided\.'K'"):
        resolve_conf({"guided": {"K": 5}})  # K is a box-matching key
    with pytest.raises(ValueError, match="'objects'"):
        resolve_conf({"objects": "o.h5"})  # the adapter's key, not the library's
    with pytest.raises(ValueError, match="'ratio'"):
        OGuL({"nn": {"ratio": 0.8}})
    assert OGuL({"name": "ogul", "objects": "o.h5"}).conf["objects"] == "o.h5"


@pytest.fixture(scope="module")
def pair_with_images(tmp_path_factory) -> tuple[dict, Path]:
    """A facade pair whose images are drawn from its boxes (a.png, b.png under a root)."""
    root = tmp_path_factory.mktemp("images")
    pair = make_facade_pair(0, grid=(3, 4), n_points=500, n_clutter=300)
    ogul_equivalence.draw_images(pair, root, ("a.png", "b.png"))
    return pair, root


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(np.asarray(a[k]), np.asarray(b[k]), equal_nan=True), k


def test_match_ogul_on_plain_arrays_equals_the_hloc_adapter(pair_with_images):
    """numpy features, objects and image arrays, a grouped conf: the adapter's matches and
    diagnostics (which reads the images from a root and takes the flat conf)."""
    pair, root = pair_with_images
    ref = OGuL({"images": str(root), "nn_check_ratio": 0.9})(matcher_data(pair))
    feats = [{"keypoints": pair[f"kp{i}"], "descriptors": pair[f"desc{i}"]} for i in (0, 1)]
    images = [cv2.imread(str(root / n), cv2.IMREAD_GRAYSCALE) for n in ("a.png", "b.png")]
    out = match_ogul(
        *feats, pair["objects0"], pair["objects1"], images, {"veto": {"nn_check_ratio": 0.9}}
    )
    assert out["matches0"].dtype == torch.long and out["matches0"].shape == (len(pair["kp0"]),)
    assert torch.equal(out["matches0"], ref["matches0"][0])
    assert torch.equal(out["matching_scores0"], ref["matching_scores0"][0])
    timings = out["diagnostics"].pop("timings")
    assert set(timings) == set(ref["timings"]) >= {"similarity", "boxes", "verification", "guided"}
    _assert_same(out["diagnostics"], ref["diagnostics"])
    assert out["diagnostics"]["homography_refined"].any()  # the images refined a homography
    # without images nothing is refined, and the matches differ
    plain = match_ogul(*feats, pair["objects0"], pair["objects1"])
    assert not plain["diagnostics"]["homography_refined"].any()
    assert not torch.equal(plain["matches0"], out["matches0"])


def test_match_ogul_reads_images_only_when_a_stage_needs_them(pair_with_images):
    pair, root = pair_with_images
    calls = []

    def image(name: str):
        return lambda: calls.append(name) or cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)

    from ogul_hloc.ogul.verify import image_evidence

    feats = [{"keypoints": pair[f"kp{i}"], "descriptors": pair[f"desc{i}"]} for i in (0, 1)]
    lazy = [lambda n=n: image_evidence(image(n)(), 0.5) for n in ("a.png", "b.png")]
    conf = {"verify": False, "refine": None}
    match_ogul(*feats, pair["objects0"], pair["objects1"], lazy, conf)
    assert calls == []
    match_ogul(*feats, pair["objects0"], pair["objects1"], lazy)
    assert calls == ["a.png", "b.png"]  # once each, for verification and refinement


def test_box_descriptors_of_two_dimensions_are_refused_naming_the_pair():
    pair = make_facade_pair(0, grid=(3, 4), n_points=200, n_clutter=100)
    feats = [{"keypoints": pair[f"kp{i}"], "descriptors": pair[f"desc{i}"]} for i in (0, 1)]
    obj1 = {**pair["objects1"], "box_descriptors": pair["objects1"]["box_descriptors"][:7]}
    with pytest.raises(ValueError, match=r"Pair \(a.png, b.png\).*dimension"):
        match_ogul(*feats, pair["objects0"], obj1, names=("a.png", "b.png"))


@pytest.mark.slow
def test_matches_equal_those_of_the_frozen_checkout(tmp_path):
    """Point for point, the adapter's matches and diagnostics on the synthetic cases of
    ``tests/ogul_equivalence.py`` equal those of the frozen checkout (BASE_COMMIT)."""
    base_root = _base_checkout(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(base_root), "OMP_NUM_THREADS": "1"}
    script = ROOT / "tests" / "ogul_equivalence.py"
    base = tmp_path / "base.npz"
    args = [sys.executable, str(script), "synthetic", str(base), "--images", str(tmp_path / "b")]
    subprocess.run(args, env=env, check=True, capture_output=True, timeout=600)
    ours = ogul_equivalence.synthetic(False, tmp_path / "ours")
    # a vetoed candidate is no longer verified, so its score is NaN (the only difference)
    theirs = ogul_equivalence.unscore_vetoed(dict(np.load(base)))
    assert len(ogul_equivalence.cases(ours)) == 16
    assert ogul_equivalence.compare(ours, theirs) == []


def test_veto_in_greedy_frees_the_boxes_of_a_vetoed_homography(monkeypatch):
    """``veto_in_greedy``: the appearance veto judges each homography inside box matching,
    the same verdict ``check_candidates`` gives it (status vetoed), and a vetoed one's boxes go
    to the next; off, the vetoed homography keeps its boxes. The veto here is an oracle that
    rejects the first fitted homography (the truth of this pair)."""
    import ogul_hloc.ogul.candidates as cands
    import ogul_hloc.ogul.match as match

    pair = make_facade_pair(3, grid=(4, 6), n_distractors=4)
    feats = [{"keypoints": pair[f"kp{i}"], "descriptors": pair[f"desc{i}"]} for i in (0, 1)]
    first = match_ogul(*feats, pair["objects0"], pair["objects1"])["diagnostics"]
    H_first = np.asarray(first["candidate_homographies"])[0]
    calls = []

    def oracle(kp0, kp1, m, Hs, hulls, conf):
        calls.append(len(Hs))
        return np.array([np.abs(H - H_first).max() < 1e-9 for H in np.asarray(Hs)], bool)

    monkeypatch.setattr(match, "appearance_veto", oracle)
    monkeypatch.setattr(cands, "appearance_veto", oracle)
    for on in (False, True):
        calls.clear()
        d = match_ogul(*feats, pair["objects0"], pair["objects1"], None, {"veto_in_greedy": on})
        d = d["diagnostics"]
        status, bp = np.asarray(d["candidate_status"]), np.asarray(d["candidate_box_pairs"])
        assert status[0] == 2 and (status[1:] != 2).all()
        reused = set(bp[bp[:, 2] == 0, 0]) & set(bp[bp[:, 2] > 0, 0])
        assert bool(reused) == on
        # on: one call per fitted homography in box matching, then check_candidates' one
        assert calls == [1] * (len(status) if on else 0) + [len(status)]


@pytest.mark.parametrize("aliked", [False, True])
def test_remaining_nn_off_leaves_the_kept_nn_and_guided_matches(aliked):
    """``remaining_nn: False``: with a kept homography, the matches are the ones that
    ``remaining_nn: True`` gives minus its NN matches among the leftover features, row for
    row; a pair without boxes (the fallback) is the same either way."""
    pair = make_facade_pair(5, grid=(4, 6), n_distractors=4)
    feats = [{"keypoints": pair[f"kp{i}"], "descriptors": pair[f"desc{i}"]} for i in (0, 1)]
    base = {"nn": {"keep_mutual_nn": True}} if aliked else {}
    runs = {}
    for on in (True, False):
        conf = {**base, "nn": {**base.get("nn", {}), "remaining_nn": on}}
        runs[on] = match_ogul(*feats, pair["objects0"], pair["objects1"], None, conf)
    d_on, d_off = runs[True]["diagnostics"], runs[False]["diagnostics"]
    assert len(d_on["homographies"]) >= 1
    src_on, src_off = np.asarray(d_on["match_source"]), np.asarray(d_off["match_source"])
    m_on, m_off = runs[True]["matches0"].numpy(), runs[False]["matches0"].numpy()
    kept = m_off >= 0
    np.testing.assert_array_equal(m_on[kept], m_off[kept])
    np.testing.assert_array_equal(src_on[kept], src_off[kept])
    extra = (m_on >= 0) & ~kept
    assert extra.sum() > 0 and (src_on[extra] == 2).all()  # only NN matches were left out
    empty = {**pair["objects1"], "boxes": np.zeros((0, 4, 2), np.float32)}
    empty["box_descriptors"] = np.zeros((len(pair["objects1"]["box_descriptors"]), 0))
    nn = base.get("nn", {})
    fb = [match_ogul(*feats, pair["objects0"], empty, None, {"nn": {**nn, "remaining_nn": on}})
          for on in (True, False)]  # fmt: skip
    assert torch.equal(fb[0]["matches0"], fb[1]["matches0"])


def test_keep_mutual_nn_above_keeps_a_reliable_supports_mutual_nn():
    """``keep_mutual_nn_above`` f: in the support of a homography that the share f of its
    mutual NN matches agree with, every mutual NN match there is kept before guided matching
    (a contradicting one too); outside it, or below f, or with fewer than
    ``nn_check_min_matches`` of them, only the agreeing ones are (the default)."""
    from ogul_hloc.ogul.nn_checks import kept_nn

    rng = np.random.default_rng(3)
    H = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, 10.0], [0.0, 0.0, 1.0]])
    hull = np.array([[100, 100], [300, 100], [300, 300], [100, 300]], float)
    n = 60
    kp0 = np.concatenate([rng.uniform(110, 290, (n, 2)), rng.uniform(400, 500, (10, 2))])
    q = np.concatenate([kp0, np.ones((len(kp0), 1))], 1) @ H.T
    kp1 = q[:, :2] / q[:, 2:]
    wrong = np.zeros(len(kp0), bool)
    wrong[:n][rng.permutation(n)[:24]] = True  # 36 of 60 (0.6) agree inside the support
    kp1[wrong] += rng.uniform(40, 80, (wrong.sum(), 2))  # beyond r_search
    mut = np.arange(len(kp0))
    conf_nn = np.full(len(kp0), -1)
    conf = flat_conf()
    inside = np.arange(len(kp0)) < n
    agreeing = np.where(inside & ~wrong, mut, -1)
    for above, want in ((None, agreeing), (0.5, np.where(inside, mut, -1)), (0.7, agreeing)):
        c = {**conf, "keep_mutual_nn_above": above}
        got = kept_nn(kp0, kp1, conf_nn, mut, H[None], [hull], c)
        np.testing.assert_array_equal(got, want, err_msg=str(above))
    few = {**conf, "keep_mutual_nn_above": 0.5, "nn_check_min_matches": n + 1}
    np.testing.assert_array_equal(kept_nn(kp0, kp1, conf_nn, mut, H[None], [hull], few), agreeing)
