"""The object stage gives the same boxes whatever torch's thread count (issue 24, part 1)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import zlib, PIL._imaging, json, sys
import cv2, numpy as np
from ogul_hloc.detection.detector import detect, load_window_detector
det = load_window_detector()
out = {}
for p in sys.argv[1:]:
    b, s = detect(cv2.imread(p)[:, :, ::-1].copy(), det, scales=(1.0,))
    out[p] = [b.astype(np.float64).tolist(), s.astype(np.float64).tolist()]
print(json.dumps(out))
"""


def boxes_with_threads(n: int, images: list[str]) -> dict:
    """The detector's boxes and scores on ``images`` in a child with ``n`` torch threads."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": str(n)}
    env["MKL_NUM_THREADS"] = str(n)
    run = subprocess.run(
        [sys.executable, "-c", CHILD, *images], env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.splitlines()[-1])


def test_boxes_do_not_depend_on_the_thread_count(shared):
    # two real photos on which the raw output maps differ in their last bits at 1 and 2 threads
    wxbs = shared("data", "wxbs")
    images = [str(wxbs / "WGLBS" / "church" / "02.png"), str(wxbs / "WGABS" / "kyiv" / "01.png")]
    one, two = boxes_with_threads(1, images), boxes_with_threads(2, images)
    assert all(len(one[p][0]) > 0 for p in images), "the photos have windows"
    assert one == two
