"""OGuL versus NN matching time per pair at 2k/4k/8k keypoints and 10/50/200 boxes (ratios).

``--boxes 0`` times a pair without boxes, where OGuL falls back to NN with a ratio test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ..match_features import build_matcher, confs
from ..synth.facade_pair import make_facade_pair, matcher_data
from ..utils.io import empty_objects


def synthetic_pair(num_kp: int, num_boxes: int, seed: int = 0) -> dict:
    """A facade pair (synth.facade_pair) with num_kp keypoints (3/4 on the facade) and num_boxes
    boxes per image (a window grid plus distractors), as a matcher data dict; with 0 boxes the
    same keypoints and no detection in either image."""
    if num_boxes == 0:
        data = synthetic_pair(num_kp, 10, seed)
        for i in (0, 1):
            data[f"objects{i}"] = empty_objects(len(data[f"objects{i}"]["box_descriptors"]))
        return data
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


def _time_pair(models: list, data: dict, repeats: int) -> tuple[list[float], list[dict]]:
    """Fastest of ``repeats`` runs per model, the models alternating (after one warm-up run
    each), so that load from other processes hits all of them alike; and the ``timings`` the
    fastest run of each model returned (OGuL's stages, empty for NN)."""
    best = [float("inf")] * len(models)
    stages: list[dict] = [{} for _ in models]
    for m in models:
        m(data)
    for _ in range(repeats):
        for k, m in enumerate(models):
            t = time.perf_counter()
            out = m(data)
            dt = time.perf_counter() - t
            if dt < best[k]:
                best[k], stages[k] = dt, dict(out.get("timings", {}))
    return best, stages


def run(kps=(2048, 4096, 8192), boxes=(10, 50, 200), repeats: int = 5, threads: int = 1):
    """Rows of {keypoints, boxes, nn_s, ogul_s, ratio, stages} measured in one run (stages:
    OGuL's seconds per stage in its fastest run)."""
    torch.set_num_threads(threads)
    nn = build_matcher(confs["NN-ratio"])
    ogul = build_matcher(confs["ogul"])
    rows = []
    for n in kps:
        for m in boxes:
            data = synthetic_pair(n, m)
            (t_nn, t_ogul), (_, stages) = _time_pair([nn, ogul], data, repeats)
            rows.append(
                {
                    "keypoints": n,
                    "boxes": m,
                    "nn_s": t_nn,
                    "ogul_s": t_ogul,
                    "ratio": t_ogul / t_nn,
                    "stages": stages,
                }
            )
    return rows


def cli(argv: list[str] | None = None) -> list[dict]:
    """Print the OGuL/NN time table."""
    p = argparse.ArgumentParser(prog="ogul benchmark speed", description=__doc__)
    p.add_argument("--keypoints", default="2048,4096,8192")
    p.add_argument("--boxes", default="10,50,200")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--breakdown", action="store_true", help="also OGuL's time per stage (ms, fastest run)"
    )
    a = p.parse_args(argv)
    rows = run(
        tuple(int(x) for x in a.keypoints.split(",")),
        tuple(int(x) for x in a.boxes.split(",")),
        a.repeats,
        a.threads,
    )
    names = list(dict.fromkeys(k for r in rows for k in r["stages"])) if a.breakdown else []
    head = f"{'keypoints':>9} {'boxes':>6} {'NN (s)':>8} {'OGuL (s)':>9} {'OGuL/NN':>8}"
    print(head + "".join(f" {n:>12}" for n in names))
    for r in rows:
        line = (
            f"{r['keypoints']:>9} {r['boxes']:>6} {r['nn_s']:8.3f} {r['ogul_s']:9.3f} "
            f"{r['ratio']:8.2f}"
        )
        print(line + "".join(f" {1e3 * r['stages'].get(n, 0.0):12.1f}" for n in names))
    if names:
        print("(stage columns: OGuL's ms per stage in its fastest run; NN runs similarity + top-2)")
    return rows
