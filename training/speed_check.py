"""Object-stage speed of two detector checkpoints, interleaved on SPB val images (×1 + ×2).

python training/speed_check.py ogul_hloc/weights/windownet.pt \
    training/checkpoints/multiclass_last.pt
"""

from __future__ import annotations

import sys
import time

import cv2
import numpy as np
import torch

from ogul_hloc.detection.detector import WindowDetector, detect
from ogul_hloc.detection.labelme import read_rgb
from ogul_hloc.detection.scenes import load_scene_split


def main() -> None:
    """Median seconds per image of each checkpoint over 3 interleaved rounds (first skipped)."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    names = load_scene_split()["spb"]["val"][:6]
    imgs = [read_rgb(f"../shared/data/spb-facades/images/{n}.jpg") for n in names]
    dets = {p: WindowDetector.from_file(p) for p in sys.argv[1:]}
    t: dict[str, list[float]] = {k: [] for k in dets}
    for _ in range(3):
        for k, d in dets.items():
            for im in imgs:
                t0 = time.perf_counter()
                detect(im, d, scales=(1.0, 2.0))
                t[k].append(time.perf_counter() - t0)
    for k, v in t.items():
        print(f"{k}: median {np.median(v[len(imgs) :]):.3f} s per image (1024 px, 1 thread)")


if __name__ == "__main__":
    main()
