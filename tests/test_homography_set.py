"""The homography set (``ogul benchmark homography``): metrics on exact matches, the random
homographies and the night relighting, and the command end to end on a tiny set."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ogul_hloc.benchmarks import homography as hs

from .conftest import run_ogul, shared_path

ROOT = Path(__file__).resolve().parents[1]


def _texture(w: int = 320, h: int = 240, seed: int = 0) -> np.ndarray:
    """A uint8 RGB image with structure at several scales (dark 'windows' on a wall)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 170, np.uint8)
    for _ in range(40):
        x, y = rng.integers(0, w - 30), rng.integers(0, h - 30)
        img[y : y + rng.integers(8, 30), x : x + rng.integers(8, 30)] = rng.integers(0, 90, 3)
    return np.clip(img + rng.integers(0, 25, img.shape), 0, 255).astype(np.uint8)


def _project(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ H.T
    return q[:, :2] / q[:, 2:]


def test_exact_matches_give_recall_one_and_zero_corner_error():
    rng = np.random.default_rng(1)
    w, h = 320, 240
    H, _ = hs.sample_homography(rng, w, h)
    p0 = rng.uniform([0, 0], [w - 1, h - 1], (200, 2))
    m = hs.match_metrics(p0, _project(H, p0), H, w, h)
    assert m["num_matches"] == m["num_correct"] == 200
    assert m["corner_error"] < 1e-3
    assert m["recall"] == {"3": 1.0, "5": 1.0, "10": 1.0}
    # 30 % outliers: USAC still finds H, only the inliers count as correct
    out = rng.uniform([0, 0], [w - 1, h - 1], (90, 2))
    m = hs.match_metrics(
        np.concatenate([p0, out]), np.concatenate([_project(H, p0), out[::-1]]), H, w, h
    )
    assert m["corner_error"] < 0.5 and m["recall"]["3"] == 1.0
    assert 200 <= m["num_correct"] < 215
    # too few matches: no H, infinite error, recall 0
    m = hs.match_metrics(p0[:3], _project(H, p0[:3]), H, w, h)
    assert m["corner_error"] is None and m["recall"]["10"] == 0.0


def test_corner_error_of_a_shifted_homography():
    H = hs.compose_homography(
        320, 240, {"yaw": 20, "pitch": -10, "roll": 5, "scale": 1.3, "dx": 0.1, "dy": 0}
    )
    shift = np.array([[1, 0, 3.0], [0, 1, 4.0], [0, 0, 1]])  # 5 px in image 1
    assert hs.corner_error(shift @ H, H, 320, 240) == pytest.approx(5.0)
    assert hs.corner_error(None, H, 320, 240) == float("inf")
    r = hs.match_metrics(np.zeros((0, 2)), np.zeros((0, 2)), H, 320, 240)
    assert r["num_matches"] == 0 and r["frac_correct"] == 0.0


def test_box_repeatability_counts_boxes_that_come_back_at_their_true_place():
    """Of four boxes, one projects outside image 1; of the three inside, two have a box of
    image 1 at their true place, the third only a box shifted by its own width."""
    H = np.array([[1.5, 0.1, 20.0], [0.05, 1.4, 10.0], [1e-4, 0.0, 1.0]])
    xywh = [(10, 10, 20, 30), (60, 20, 20, 30), (100, 60, 30, 30), (300, 10, 30, 30)]
    q0 = np.array([[[x, y], [x + a, y], [x + a, y + b], [x, y + b]] for x, y, a, b in xywh], float)
    proj = _project(H, q0.reshape(-1, 2)).reshape(-1, 4, 2)
    width = proj[2, 1, 0] - proj[2, 0, 0]
    q1 = np.stack([proj[0], proj[1][::-1], proj[2] + [width, 0]])  # either corner order
    assert hs.box_repeatability(q0, q1, H, 320, 240) == (3, 2)
    assert hs.box_repeatability(q0, q1[:0], H, 320, 240) == (3, 0)
    assert hs.box_repeatability(q0[:0], q1, H, 320, 240) == (0, 0)
    rows = {"p0": {"census": {"repeat": [3, 2]}}, "p1": {"census": {"repeat": [4, 1]}}}
    res = {"pairs": [{"id": "p0", "night_side": None}, {"id": "p1", "night_side": 1}],
           "methods": {"sift+ogul": {"pairs": rows}}}  # fmt: skip
    table = hs.format_repeatability(res).splitlines()
    assert table[1].split() == ["sift+ogul", "day", "1", "0.667", "0.667"]
    assert table[2].split() == ["sift+ogul", "night", "1", "0.250", "0.250"]


def test_homography_parameters_and_ranges():
    w, h = 400, 300
    # without viewpoint and roll, H scales about the image centre, then shifts
    H = hs.compose_homography(
        w, h, {"yaw": 0, "pitch": 0, "roll": 0, "scale": 2, "dx": 0.1, "dy": 0}
    )
    c = np.array([[(w - 1) / 2, (h - 1) / 2]])
    np.testing.assert_allclose(_project(H, c + [[10, 5]]), c + [[20 + 0.1 * w, 10]], atol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(50):
        H, p = hs.sample_homography(rng, w, h)
        assert abs(p["yaw"]) <= hs.YAW_DEG and abs(p["pitch"]) <= hs.PITCH_DEG
        assert abs(p["roll"]) <= hs.ROLL_DEG
        assert hs.SCALE_RANGE[0] <= p["scale"] <= hs.SCALE_RANGE[1]
        assert min(p["overlap0"], p["overlap1"]) >= hs.MIN_OVERLAP
        np.testing.assert_allclose(hs.compose_homography(w, h, p), H)
    # a viewpoint change is a perspective (not affine) map
    Hv = hs.compose_homography(
        w, h, {"yaw": 40, "pitch": 0, "roll": 0, "scale": 1, "dx": 0, "dy": 0}
    )
    assert abs(Hv[2, 0]) > 1e-4


def test_pairs_and_relighting_are_deterministic_per_seed():
    img = _texture()
    a = hs.make_pair(img, seed=3, index=1, night="all")
    b = hs.make_pair(img, seed=3, index=1, night="all")
    c = hs.make_pair(img, seed=4, index=1, night="all")
    assert a["night_side"] == 1  # the warped query side
    np.testing.assert_array_equal(a["H"], b["H"])
    for x, y in zip(a["images"], b["images"]):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a["H"], c["H"])
    assert hs.make_pair(img, 3, 0, "half")["night_side"] is None  # even pairs stay by day
    assert hs.make_pair(img, 3, 1, "none")["night_side"] is None
    night = hs.relight_night(img, np.random.default_rng(5))
    assert night.shape == img.shape and night.dtype == np.uint8
    assert night.mean() < 0.6 * img.mean()  # darker
    np.testing.assert_array_equal(night, hs.relight_night(img, np.random.default_rng(5)))
    assert not np.array_equal(night, hs.relight_night(img, np.random.default_rng(6)))


def test_exact_correspondences_lie_in_both_images():
    w, h = 320, 240
    H, _ = hs.sample_homography(np.random.default_rng(2), w, h)
    c = hs.exact_correspondences(H, w, h)
    assert len(c) > 100
    np.testing.assert_allclose(_project(H, c[:, :2]), c[:, 2:], atol=1e-6)
    assert (c[:, 2] >= 0).all() and (c[:, 2] <= w - 1).all() and (c[:, 3] <= h - 1).all()


@pytest.mark.shared
def test_sources_exclude_the_detector_training_images():
    data = shared_path("data")
    seen = json.loads((hs.SPLITS_DIR / "labelmefacade_split.json").read_text())["train"]
    seen = {Path(n).stem for n in seen}
    sources = hs.source_images(data)
    stems = {Path(s).stem for s in sources if s.startswith("labelmefacade")}
    assert stems and not stems & seen
    assert not any("night" in s for s in sources)
    scene = json.loads((hs.SPLITS_DIR / "scene_split.json").read_text())
    spb = {Path(s).stem for s in sources if s.startswith("spb")}
    assert spb == set(scene["spb"]["test"])
    assert any(s.startswith("evd/") for s in sources)
    assert any(s.startswith("magsac-facades/") for s in sources)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return run_ogul("benchmark", "homography", *args, timeout=300)


def test_cli_bad_root_is_a_one_line_error(tmp_path):
    r = _cli("--out", str(tmp_path), "--root", str(tmp_path / "missing"))
    assert r.returncode == 2
    assert str(tmp_path / "missing") in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_cli_missing_detector_weights_is_a_one_line_error(tmp_path):
    r = _cli("--out", str(tmp_path), "--detector-weights", str(tmp_path / "none.pt"))
    assert r.returncode == 2
    assert "none.pt" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "results.json").exists()


@pytest.mark.shared
@pytest.mark.slow
def test_cli_tiny_set(tmp_path):
    data, weights = shared_path("data"), shared_path("weights")
    methods = "sift+nn-mutual,sift+ogul"
    args = ["--pairs", "4", "--night", "half", "--methods", methods, "--seed", "1"]
    args += ["--out", str(tmp_path), "--root", str(data), "--weights-dir", str(weights)]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "results.json").read_text())
    assert [p["id"] for p in res["pairs"]] == ["p0000", "p0001", "p0002", "p0003"]
    assert [p["night_side"] is None for p in res["pairs"]] == [True, False, True, False]
    assert res["pairs"][0]["source"] == res["pairs"][1]["source"]  # two pairs per photo
    for m in methods.split(","):
        rows = res["methods"][m]["pairs"]
        assert set(rows) == {"p0000", "p0001", "p0002", "p0003"}
        assert all(0 <= row["num_correct"] <= row["num_matches"] for row in rows.values())
    # by day, plain SIFT on a real photo and its warp gets the homography
    day = [res["methods"]["sift+nn-mutual"]["pairs"][i] for i in ("p0000", "p0002")]
    assert all(d["recall"]["10"] == 1.0 for d in day)
    assert all("census" in row for row in res["methods"]["sift+ogul"]["pairs"].values())
    assert "sift+ogul" in r.stdout and "no right" in r.stdout and "boxes repeated" in r.stdout
    assert all(
        len(row["census"]["repeat"]) == 2 for row in res["methods"]["sift+ogul"]["pairs"].values()
    )
    # a rerun reuses the images and stores
    r2 = _cli(*args)
    assert r2.returncode == 0 and "Skipping extraction" in r2.stderr
    # the shipped weights given as a file: their own object store, the same OGuL rows
    wn = tmp_path / "wn.pt"
    wn.write_bytes((ROOT / "ogul_hloc" / "weights" / "windownet.pt").read_bytes())
    r3 = _cli(*args, "--detector-weights", str(wn))
    assert r3.returncode == 0, r3.stderr[-2000:]
    res3 = json.loads((tmp_path / "results.json").read_text())
    assert res3["conf"]["detector_weights"] == str(wn)

    def untimed(rows: dict) -> dict:
        return {k: {f: v for f, v in row.items() if f != "match_time_s"} for k, row in rows.items()}

    assert untimed(res3["methods"]["sift+ogul"]["pairs"]) == untimed(
        res["methods"]["sift+ogul"]["pairs"]
    )
    assert list(tmp_path.glob("*-work/objects-*-wn-*.h5"))
