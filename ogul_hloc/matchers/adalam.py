"""AdaLAM (kornia) outlier filtering on top of nearest-neighbour matches."""

from __future__ import annotations

import math

import torch

from ..utils.base_model import BaseModel


class AdaLAM(BaseModel):
    """kornia's AdaLAM: local affine verification of NN matches (runs offline)."""

    default_conf = {"default_scale": 4.0, "config": {}}
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]

    def _init(self, conf: dict) -> None:
        pass

    @staticmethod
    def _lafs(data: dict, i: int, default_scale: float) -> torch.Tensor:
        from kornia.feature import laf_from_center_scale_ori

        kp = data[f"keypoints{i}"].float()
        n = kp.shape[1]
        scales = data.get(f"scales{i}")
        oris = data.get(f"oris{i}")
        scale = scales.float() if scales is not None else torch.full((1, n), default_scale)
        ori = oris.float() * 180.0 / math.pi if oris is not None else torch.zeros(1, n)
        return laf_from_center_scale_ori(kp, scale.reshape(1, n, 1, 1), ori.reshape(1, n, 1))

    def _forward(self, data: dict) -> dict:
        from kornia.feature import match_adalam
        from kornia.feature.adalam import get_adalam_default_config

        d0 = data["descriptors0"][0].t().float()
        d1 = data["descriptors1"][0].t().float()
        n0 = d0.shape[0]
        m0 = -torch.ones(1, n0, dtype=torch.long)
        s0 = torch.zeros(1, n0)
        if n0 < 2 or d1.shape[0] < 2:
            return {"matches0": m0, "matching_scores0": s0}
        cfg = get_adalam_default_config()
        cfg.update(self.conf["config"])
        cfg["device"] = torch.device("cpu")
        hw0 = hw1 = None
        if "image_size0" in data:
            hw0 = tuple(int(v) for v in data["image_size0"][0].flip(0))
            hw1 = tuple(int(v) for v in data["image_size1"][0].flip(0))
        dists, idx = match_adalam(
            torch.nn.functional.normalize(d0, dim=1),
            torch.nn.functional.normalize(d1, dim=1),
            self._lafs(data, 0, self.conf["default_scale"]),
            self._lafs(data, 1, self.conf["default_scale"]),
            config=cfg,
            hw1=hw0,
            hw2=hw1,
        )
        if len(idx):
            m0[0, idx[:, 0]] = idx[:, 1]
            s0[0, idx[:, 0]] = (1 - dists.reshape(-1) ** 2 / 2).clamp(0, 1)
        return {"matches0": m0, "matching_scores0": s0}
