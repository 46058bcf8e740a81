"""OGuL versus NN matching time per pair at 2k/4k/8k keypoints and 10/50/200 boxes (ratios)."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ..match_features import build_matcher, confs
from ..synth.facade_pair import make_facade_pair, matcher_data


def synthetic_pair(num_kp: int, num_boxes: int, seed: int = 0) -> dict:
    """A facade pair (synth.facade_pair) with num_kp keypoints (3/4 on the facade) and num_boxes
    boxes per image (a window grid plus distractors), as a matcher data dict."""
    cols = max(1, int(np.sqrt(num_boxes * 4 / 3)))
    rows = max(1, num_boxes // cols)
    n_points = (3 * num_kp) // 4
    pair = make_facade_pair(
        seed,
        grid=(rows, cols),
        n_distractors=num_boxes - rows * cols,
        n_points=n_points,
        n_clutter=num_kp - n_points,
    )
    return matcher_data(pair)


def _time_pair(models: list, data: dict, repeats: int) -> list[float]:
    """Fastest of ``repeats`` runs per model, the models alternating (after one warm-up run
    each), so that load from other processes hits all of them alike."""
    best = [float("inf")] * len(models)
    for m in models:
        m(data)
    for _ in range(repeats):
        for k, m in enumerate(models):
            t = time.perf_counter()
            m(data)
            best[k] = min(best[k], time.perf_counter() - t)
    return best


def run(kps=(2048, 4096, 8192), boxes=(10, 50, 200), repeats: int = 5, threads: int = 1):
    """Rows of {keypoints, boxes, nn_s, ogul_s, ratio} measured in one run."""
    torch.set_num_threads(threads)
    nn = build_matcher(confs["NN-ratio"])
    ogul = build_matcher(confs["ogul"])
    rows = []
    for n in kps:
        for m in boxes:
            data = synthetic_pair(n, m)
            t_nn, t_ogul = _time_pair([nn, ogul], data, repeats)
            rows.append(
                {"keypoints": n, "boxes": m, "nn_s": t_nn, "ogul_s": t_ogul, "ratio": t_ogul / t_nn}
            )
    return rows


def cli(argv: list[str] | None = None) -> list[dict]:
    """Print the OGuL/NN time table."""
    p = argparse.ArgumentParser(prog="ogul benchmark speed", description=__doc__)
    p.add_argument("--keypoints", default="2048,4096,8192")
    p.add_argument("--boxes", default="10,50,200")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    rows = run(
        tuple(int(x) for x in a.keypoints.split(",")),
        tuple(int(x) for x in a.boxes.split(",")),
        a.repeats,
        a.threads,
    )
    print(f"{'keypoints':>9} {'boxes':>6} {'NN (s)':>8} {'OGuL (s)':>9} {'OGuL/NN':>8}")
    for r in rows:
        print(
            f"{r['keypoints']:>9} {r['boxes']:>6} {r['nn_s']:8.3f} {r['ogul_s']:9.3f} "
            f"{r['ratio']:8.2f}"
        )
    return rows
