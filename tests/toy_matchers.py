"""A small object-guided matcher outside the package, found by conf alone
(``model.name: tests.toy_matchers``): mutual nearest neighbours kept only inside boxes."""

from __future__ import annotations

import numpy as np
import torch

from ogul_hloc.utils.base_model import BaseModel
from ogul_hloc.utils.io import read_objects


def inside(keypoints: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, M): keypoint n lies in the axis-aligned bounds of box quad m (M×4×2)."""
    lo, hi = boxes.min(1), boxes.max(1)  # (M, 2)
    kp = keypoints[:, None, :]
    return np.all((kp >= lo[None]) & (kp <= hi[None]), axis=-1)


def mutual_nn(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """(K, 2) mutual nearest neighbours of two D×N descriptor sets by dot product."""
    if d0.shape[1] == 0 or d1.shape[1] == 0:
        return np.zeros((0, 2), int)
    sim = d0.T @ d1
    best = sim.argmax(1)
    i = np.nonzero(sim.argmax(0)[best] == np.arange(len(best)))[0]
    return np.stack([i, best[i]], 1)


class BoxGuidedNN(BaseModel):
    """Mutual NN keypoint matches whose keypoints both lie in boxes of the object store."""

    default_conf = {"objects": None}
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]
    store_inputs = ("objects",)

    def _init(self, conf: dict) -> None:
        if conf["objects"] is None:
            raise ValueError("BoxGuidedNN needs conf['objects'], an object store")

    def _forward(self, data: dict) -> dict:
        kp = [data[f"keypoints{i}"][0].numpy() for i in (0, 1)]
        desc = [data[f"descriptors{i}"][0].numpy() for i in (0, 1)]
        objs = [read_objects(self.conf["objects"], data[f"name{i}"]) for i in (0, 1)]
        m = mutual_nn(desc[0], desc[1])
        in0 = inside(kp[0], objs[0]["boxes"]).any(1)
        in1 = inside(kp[1], objs[1]["boxes"]).any(1)
        ok = in0[m[:, 0]] & in1[m[:, 1]]
        matches0 = torch.full((len(kp[0]),), -1, dtype=torch.long)
        scores0 = torch.zeros(len(kp[0]))
        kept = torch.from_numpy(m[ok])
        matches0[kept[:, 0]] = kept[:, 1]
        scores0[kept[:, 0]] = 1.0
        return {"matches0": matches0[None], "matching_scores0": scores0[None]}
