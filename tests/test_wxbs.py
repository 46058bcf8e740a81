"""WxBS benchmark: RANSAC at several random states, deterministic per state, and its tables."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from ogul_hloc import cli
from ogul_hloc.benchmarks import wxbs
from ogul_hloc.detection.detector import WEIGHTS_PATH
from ogul_hloc.utils.io import read_objects
from tests.conftest import run_ogul
from tests.test_detector import render_facade

REPO = Path(__file__).resolve().parents[1]


def noisy_pair(shared, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A real pair's hand-marked correspondences, 1 px noise, as many uniform outliers."""
    corrs = wxbs.load_corrs(shared("data", "wxbs", "WGABS", "kremlin", "corrs.txt"))
    p0, p1 = corrs[:, :2], corrs[:, 2:]
    n = len(p0)
    out0, out1 = rng.uniform(0, p0.max(0), (n, 2)), rng.uniform(0, p1.max(0), (n, 2))
    q0 = np.r_[p0 + rng.normal(0, 1, p0.shape), out0]
    q1 = np.r_[p1 + rng.normal(0, 1, p1.shape), out1]
    return q0, q1, corrs


def test_ransac_states_differ_and_repeat(shared):
    p0, p1, corrs = noisy_pair(shared, np.random.default_rng(0))
    Fs = [wxbs.estimate_f(p0, p1, s) for s in range(4)]
    assert all(F is not None and F.shape == (3, 3) for F in Fs)
    unit = [F.ravel() / np.linalg.norm(F) * np.sign(F.ravel()[-1]) for F in Fs]
    # the state reaches USAC: the four draws do not all give one F ...
    assert len({np.round(u, 8).tobytes() for u in unit}) > 1
    # ... and one state is one F, every time
    assert np.array_equal(wxbs.estimate_f(p0, p1, 2), Fs[2])
    rec = wxbs.state_recalls(p0, p1, corrs, 3)
    assert rec.shape == (3, 20) and np.array_equal(rec[2], wxbs.pair_recall(Fs[2], corrs))
    assert rec[:, 5].min() > 0.8  # half outliers, F still right on the GT


def test_degenerate_matches_give_no_f():
    p = np.zeros((20, 2))
    assert wxbs.estimate_f(p, p, 0) is None  # all points equal: no F, no exception
    assert wxbs.estimate_f(p[:7], p[:7], 0) is None


def test_tables_print_a_dash_for_an_empty_split():
    pair = {"recall": [0.5] * 20, "recall_std": [0.1] * 20, "num_matches": 9, "match_time_s": 0.1}
    result = {
        "thresholds": list(range(20)),
        "ransac_states": 5,
        "night_pairs": [],
        "methods": {"sift+nn-ratio": {"pairs": {"WGABS/kyiv": pair}}},
    }
    summary, pairs = wxbs.format_summary(result), wxbs.format_pairs(result)
    assert "nan" not in summary and wxbs.DASH in summary and "0.500" in summary
    assert "0.500 ± 0.100" in pairs and "5 RANSAC states" in pairs


def test_detector_weights_option_reaches_the_object_stage(shared, tmp_path):
    """`ogul benchmark wxbs --detector-weights W`: the OGuL object stage loads W (its operating
    threshold is in the store, which gets its own name); a missing file is a one-line error
    (exit 2) before any stage runs, from a fresh process."""
    weights_dir = shared("weights")
    ckpt = REPO / "training" / "checkpoints" / "multiclass_last.pt"
    thr = float(torch.load(ckpt, map_location="cpu", weights_only=False)["score_threshold"])
    shipped = float(
        torch.load(WEIGHTS_PATH, map_location="cpu", weights_only=False)["score_threshold"]
    )
    assert abs(thr - shipped) > 1e-3  # the two checkpoints are told apart by the threshold
    root = tmp_path / "wxbs"
    scene = root / "WGBS" / "shift"
    scene.mkdir(parents=True)
    img = render_facade(3, (240, 320))[0]
    cv2.imwrite(str(scene / "01.png"), img[:, :300])
    cv2.imwrite(str(scene / "02.png"), img[:, 9:309])
    xy = np.stack(np.meshgrid(np.arange(20, 280, 30), np.arange(20, 220, 30)), -1).reshape(-1, 2)
    np.savetxt(scene / "corrs.txt", np.concatenate([xy, xy - [9, 0]], 1))
    out, work = tmp_path / "res.json", tmp_path / "work"
    argv = ["benchmark", "wxbs", "--root", root, "--out", out, "--work-dir", work, "--methods",
            "sift+ogul", "--weights-dir", weights_dir, "--ransac-states", "1"]  # fmt: skip
    assert cli.main([*map(str, argv), "--detector-weights", str(ckpt)]) == 0
    assert json.loads(out.read_text())["detector_weights"] == str(ckpt)
    (store,) = work.glob("objects-*multiclass_last-*.h5")
    det = json.loads(read_objects(store, "WGBS/shift/01.png")["attrs"]["detector"])
    assert det["options"]["path"] == str(ckpt.resolve())
    assert abs(det["score_threshold"] - thr) < 1e-6
    argv[argv.index(out)] = tmp_path / "res2.json"
    proc = run_ogul(*argv, "--detector-weights", tmp_path / "nope.pt")
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(lines) == 1 and "nope.pt" in lines[0] and not (tmp_path / "res2.json").exists()
