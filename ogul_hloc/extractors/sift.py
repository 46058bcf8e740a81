"""Upright RootSIFT with pycolmap (the paper's baseline local feature)."""

from __future__ import annotations

import warnings

import numpy as np
import pycolmap
import torch

from ..utils.base_model import BaseModel


class SIFT(BaseModel):
    """pycolmap SIFT; keypoints returned in hloc's convention (COLMAP's minus 0.5)."""

    default_conf = {
        "max_num_features": 4096,
        "upright": True,
        "rootsift": True,
        "peak_threshold": 0.0066666,
        "first_octave": -1,
        "num_threads": 1,
    }
    required_inputs = ["image"]

    def _init(self, conf: dict) -> None:
        opts = pycolmap.FeatureExtractionOptions()
        opts.num_threads = int(conf["num_threads"])
        opts.max_image_size = 100000
        opts.sift.max_num_features = int(conf["max_num_features"])
        opts.sift.upright = bool(conf["upright"])
        opts.sift.peak_threshold = float(conf["peak_threshold"])
        opts.sift.first_octave = int(conf["first_octave"])
        opts.sift.normalization = (
            pycolmap.Normalization.L1_ROOT if conf["rootsift"] else pycolmap.Normalization.L2
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.sift = pycolmap.Sift(opts, pycolmap.Device.cpu)

    def _forward(self, data: dict) -> dict:
        image = data["image"]  # (1, 1, H, W) float in [0, 1]
        gray = np.ascontiguousarray(image[0, 0].cpu().numpy().astype(np.float32))
        kp, desc = self.sift.extract(gray)
        kp = np.asarray(kp, np.float32).reshape(-1, 4)
        desc = np.asarray(desc, np.float32).reshape(-1, 128)
        if self.conf["max_num_features"] and len(kp) > self.conf["max_num_features"]:
            keep = np.argsort(-kp[:, 2])[: self.conf["max_num_features"]]
            kp, desc = kp[keep], desc[keep]
        norms = np.linalg.norm(desc, axis=1, keepdims=True)
        desc = desc / np.maximum(norms, 1e-8)
        return {
            "keypoints": torch.from_numpy(kp[:, :2] - 0.5)[None],
            "scales": torch.from_numpy(kp[:, 2])[None],
            "oris": torch.from_numpy(kp[:, 3])[None],
            "scores": torch.from_numpy(kp[:, 2].copy())[None],
            "descriptors": torch.from_numpy(desc.T.copy())[None],
        }
