"""``python -m ogul_hloc.detection.train`` in a fresh process: train, resume, bad input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from ogul_hloc.detection.train import weights_licence

ROOT = Path(__file__).resolve().parents[1]


def _train(*args: object, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "ogul_hloc.detection.train", *map(str, args)]
    return subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_trains_three_classes_on_spb_and_resumes(tmp_path, shared):
    """A 4-step schedule stopped at step 2 (four SPB photos) writes a checkpoint of three
    classes, not final, and a resume state; a resume with other night flags is refused (one
    line naming the state, status 2), and resuming without them finishes the schedule with the
    stored ones."""
    spb = shared("data", "spb-facades")
    common = ["--spb", spb, "--classes", "window,door,sign", "--batch", 2, "--crop", 128,
              "--max-images", 4, "--no-calibrate"]  # fmt: skip
    night = ["--extended-night", "--low-light", "--p-night", 0.8]
    r = _train(*common, *night, "--steps", 4, "--stop-step", 2, "--out", tmp_path / "x.pt",
               cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    ckpt = torch.load(tmp_path / "x.pt", map_location="cpu", weights_only=False)
    assert ckpt["classes"] == ["window", "door", "sign"]
    assert ckpt["meta"]["steps"] == 2 and ckpt["meta"]["train_sets"] == ["spb"]
    assert not ckpt["meta"]["final"]
    assert ckpt["meta"]["licence"] == "Trained on SPB facades (CC0)."
    assert (tmp_path / "x.resume.pt").exists()
    resume = ["--resume", tmp_path / "x.resume.pt", "--out", tmp_path / "x.pt"]
    r = _train(*common, *resume, "--extended-night", "--floodlit", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(tmp_path / "x.resume.pt") in r.stderr and "floodlit" in r.stderr
    assert "low_light" not in r.stderr and "extended (" not in r.stderr
    r = _train(*common, *resume, "--low-light", cwd=tmp_path)  # as stored: absent ones too
    assert r.returncode == 0, r.stderr
    ckpt = torch.load(tmp_path / "x.pt", map_location="cpu", weights_only=False)
    assert ckpt["meta"]["steps"] == 4 and ckpt["meta"]["final"]
    assert ckpt["meta"]["extended_night"] and ckpt["meta"]["low_light"]
    assert ckpt["meta"]["p_night"] == 0.8 and not ckpt["meta"]["floodlit"]


def test_bad_input_is_one_line_naming_it_with_status_2(tmp_path):
    """A missing data folder, a class list that is not a prefix of the classes, a missing
    teacher and a night sub-rendering without the extended one: one line on stderr naming the
    flag, exit status 2, nothing written."""
    missing = tmp_path / "no-such-folder"
    r = _train("--spb", missing, "--steps", 1, "--out", tmp_path / "y.pt", cwd=tmp_path)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and str(missing) in r.stderr
    r = _train("--classes", "door", "--out", tmp_path / "y.pt", cwd=tmp_path)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--classes" in r.stderr
    teacher = tmp_path / "no-teacher.pt"
    r = _train("--pseudo-teacher", teacher, "--steps", 1, "--out", tmp_path / "y.pt", cwd=tmp_path)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--pseudo-teacher" in r.stderr
    assert str(teacher) in r.stderr
    r = _train("--projection", "--steps", 1, "--out", tmp_path / "y.pt", cwd=tmp_path)
    assert r.returncode == 2  # a night sub-rendering without --extended-night
    assert len(r.stderr.strip().splitlines()) == 1 and "--projection" in r.stderr
    assert "--extended-night" in r.stderr
    assert not list(tmp_path.glob("y*"))


def test_labelmefacades_terms_pass_to_weights_trained_on_it_or_from_it():
    """LabelMeFacade in the training sets, or in the weights a run starts from, makes the
    weights non-commercial; SPB alone (CC0) does not."""
    lmf = weights_licence(["labelmefacade", "spb"])
    assert "non-commercial" in lmf and "LabelMeFacade" in lmf
    assert "non-commercial" not in weights_licence(["spb"])
    from_lmf = weights_licence(["spb"], lmf)
    assert "non-commercial" in from_lmf and "from weights trained on LabelMeFacade" in from_lmf
    spb = weights_licence(["spb"])
    assert "non-commercial" not in weights_licence(["spb"], spb)


def test_frozen_aliked_trains_from_the_command_line_and_refuses_a_warm_start(tmp_path, shared):
    """``--frozen-aliked W`` trains a fresh model on ALIKED's blocks (its config in the
    checkpoint); with ``--init`` it is refused before any data are read (one line, status 2)."""
    spb = shared("data", "spb-facades")
    w = shared("weights", "aliked", "aliked-n16.pth")
    common = ["--spb", spb, "--batch", 2, "--crop", 96, "--max-images", 2, "--no-calibrate"]
    r = _train(*common, "--frozen-aliked", w, "--steps", 1, "--out", tmp_path / "f.pt",
               cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    ckpt = torch.load(tmp_path / "f.pt", map_location="cpu", weights_only=False)
    assert ckpt["config"] == {"arch": "aliked-frozen", "model_name": "aliked-n16", "neck": 64}
    assert ckpt["meta"]["backbone_weights"] == str(w) and ckpt["meta"]["steps"] == 1
    r = _train(*common, "--frozen-aliked", w, "--init", tmp_path / "f.pt", "--steps", 1,
               "--out", tmp_path / "g.pt", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--frozen-aliked" in r.stderr and "--init" in r.stderr
    assert not list(tmp_path.glob("g*"))
