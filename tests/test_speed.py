"""ogul benchmark speed on real pairs (--pairs wxbs) and the bounded image-evidence cache."""

from __future__ import annotations

import numpy as np
import pytest

from ogul_hloc.benchmarks import speed

from .conftest import run_ogul, shared_path


@pytest.mark.shared
@pytest.mark.slow
def test_wxbs_speed_benchmark_as_a_process(tmp_path):
    """One real WxBS pair with boxes (its stores built from scratch): both methods timed, the
    ratio printed, OGuL's breakdown with its image stages and refinement."""
    scene = shared_path("data", "wxbs", "WGLBS", "silasveta2")
    weights = shared_path("weights")
    (tmp_path / "root" / "WGLBS").mkdir(parents=True)
    (tmp_path / "root" / "WGLBS" / "silasveta2").symlink_to(scene)
    p = run_ogul("benchmark", "speed", "--pairs", "wxbs", "--root", tmp_path / "root",
                 "--work-dir", tmp_path / "work", "--features", "sift", "--repeats", "1",
                 "--weights-dir", weights)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    head = lines[0].split()
    row = next(line.split() for line in lines if line.split()[:1] == ["sift"])
    assert row[1] == "1"
    nn_s, ogul_s, ratio = map(float, row[2:5])
    assert nn_s > 0 and ogul_s > 0 and ratio == pytest.approx(ogul_s / nn_s, abs=0.02)
    for stage in ("reading", "maps", "boxes", "verification", "refinement", "guided", "nn"):
        assert stage in head
    stage_ms = np.array(row[5:], float)
    assert len(stage_ms) == len(speed._stage_names([{"stages": dict.fromkeys(speed.STAGES)}]))
    # image reading (the first stage column) is paid on every cold run: two images read
    assert stage_ms[0] > 0 and (tmp_path / "work" / "feats-sift.h5").exists()


def test_wxbs_speed_benchmark_names_a_missing_root(tmp_path):
    p = run_ogul("benchmark", "speed", "--pairs", "wxbs", "--root", tmp_path / "nowhere")
    assert p.returncode == 2
    last = p.stderr.strip().splitlines()[-1]
    assert "nowhere" in last and "error" in last
