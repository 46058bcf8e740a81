"""OGuL versus NN matching time per pair at 2k/4k/8k keypoints and 10/50/200 boxes (ratios)."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ..match_features import build_matcher, confs


def synthetic_pair(num_kp: int, num_boxes: int, seed: int = 0, dim: int = 128) -> dict:
    """A facade-like pair: keypoints and window quads related by a known homography."""
    rng = np.random.default_rng(seed)
    w, h = 1024, 768
    H = np.array([[0.9, 0.05, 40.0], [-0.03, 0.95, 20.0], [1e-5, 2e-5, 1.0]])
    kp0 = rng.uniform([0, 0], [w, h], (num_kp, 2))
    p = np.c_[kp0, np.ones(num_kp)] @ H.T
    kp1 = p[:, :2] / p[:, 2:] + rng.normal(0, 1.0, (num_kp, 2))
    d0 = rng.normal(size=(dim, num_kp))
    d1 = d0 + rng.normal(0, 1.2, (dim, num_kp))
    perm = rng.permutation(num_kp)
    cols = int(np.ceil(np.sqrt(num_boxes * w / h)))
    rows = int(np.ceil(num_boxes / cols))
    bw, bh = w / cols * 0.5, h / rows * 0.5
    ij = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2)[:num_boxes]
    x0 = ij[:, 0] * w / cols + bw / 2
    y0 = ij[:, 1] * h / rows + bh / 2
    q0 = np.stack(
        [np.c_[x0, y0], np.c_[x0 + bw, y0], np.c_[x0 + bw, y0 + bh], np.c_[x0, y0 + bh]], 1
    )
    qh = np.concatenate([q0, np.ones((*q0.shape[:2], 1))], -1) @ H.T
    q1 = qh[..., :2] / qh[..., 2:] + rng.normal(0, 1.0, q0.shape)
    bd0 = rng.normal(size=(64, num_boxes))
    bd1 = bd0 + rng.normal(0, 0.5, bd0.shape)

    def objects(q, bd):
        return {
            "boxes": q.astype(np.float32),
            "box_scores": np.ones(len(q), np.float32),
            "box_source": np.ones(len(q), np.uint8),
            "box_descriptors": (bd / np.linalg.norm(bd, axis=0)).astype(np.float32),
            "vps": np.zeros((0, 3)),
            "vp_kinds": np.zeros(0, np.int8),
            "box_vps": -np.ones((len(q), 2), np.int16),
            "box_plane": -np.ones(len(q), np.int16),
        }

    def t(x):
        return torch.from_numpy(np.asarray(x, np.float32))[None]

    return {
        "name0": "a",
        "name1": "b",
        "keypoints0": t(kp0),
        "keypoints1": t(kp1[perm]),
        "descriptors0": t(d0 / np.linalg.norm(d0, axis=0)),
        "descriptors1": t((d1 / np.linalg.norm(d1, axis=0))[:, perm]),
        "scores0": t(np.ones(num_kp)),
        "scores1": t(np.ones(num_kp)),
        "image_size0": t([w, h]),
        "image_size1": t([w, h]),
        "objects0": objects(q0, bd0),
        "objects1": objects(q1, bd1),
    }


def _time(model, data, repeats: int) -> float:
    model(data)
    t = time.perf_counter()
    for _ in range(repeats):
        model(data)
    return (time.perf_counter() - t) / repeats


def run(kps=(2048, 4096, 8192), boxes=(10, 50, 200), repeats: int = 3, threads: int = 1):
    """Rows of {keypoints, boxes, nn_s, ogul_s, ratio} measured in one run."""
    torch.set_num_threads(threads)
    nn = build_matcher(confs["NN-ratio"])
    ogul = build_matcher(confs["ogul"])
    rows = []
    for n in kps:
        for m in boxes:
            data = synthetic_pair(n, m)
            t_nn = _time(nn, data, repeats)
            t_ogul = _time(ogul, data, repeats)
            rows.append(
                {"keypoints": n, "boxes": m, "nn_s": t_nn, "ogul_s": t_ogul, "ratio": t_ogul / t_nn}
            )
    return rows


def cli(argv: list[str] | None = None) -> list[dict]:
    """Print the OGuL/NN time table."""
    p = argparse.ArgumentParser(prog="ogul benchmark speed", description=__doc__)
    p.add_argument("--keypoints", default="2048,4096,8192")
    p.add_argument("--boxes", default="10,50,200")
    p.add_argument("--repeats", type=int, default=3)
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


main = cli
