"""ALIKED local features (kornia), loaded offline from a local weights file."""

from __future__ import annotations

from pathlib import Path

import torch

from ..utils.base_model import BaseModel

WEIGHT_NAMES = ("aliked-t16", "aliked-n16", "aliked-n16rot", "aliked-n32")


def resolve_aliked_weights(model_name: str, weights: str | Path | None) -> Path:
    """Find the .pth of an ALIKED model from a file or a folder path; error when absent."""
    if weights is None:
        raise ValueError(
            f"ALIKED needs a local weights path (conf 'weights'): a '{model_name}.pth' file or "
            "a folder holding it, e.g. ../shared/weights/aliked/. Nothing is downloaded."
        )
    path = Path(weights)
    if path.is_dir():
        path = path / f"{model_name}.pth"
    if not path.exists():
        raise FileNotFoundError(f"ALIKED weights not found: {path}")
    return path


def load_aliked(model_name: str, weights: str | Path | None, **kwargs):
    """Build kornia's ALIKED and load its state dict from a local file."""
    from kornia.feature import ALIKED

    if model_name not in WEIGHT_NAMES:
        raise ValueError(f"Unknown ALIKED model {model_name}; expected one of {WEIGHT_NAMES}")
    path = resolve_aliked_weights(model_name, weights)
    model = ALIKED(model_name=model_name, **kwargs)
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except Exception as e:
        raise RuntimeError(f"Cannot load ALIKED weights from {path}: {e}") from e
    return model.eval()


class ALIKEDExtractor(BaseModel):
    """kornia ALIKED: keypoints, scores and 128-d descriptors."""

    default_conf = {
        "model_name": "aliked-n16",
        "max_num_keypoints": 4096,
        "detection_threshold": 0.2,
        "nms_radius": 2,
        "weights": None,
    }
    required_inputs = ["image"]

    def _init(self, conf: dict) -> None:
        self.net = load_aliked(
            conf["model_name"],
            conf["weights"],
            max_num_keypoints=conf["max_num_keypoints"],
            detection_threshold=conf["detection_threshold"],
            nms_radius=conf["nms_radius"],
        )

    def _forward(self, data: dict) -> dict:
        image = data["image"]
        if image.shape[1] == 1:
            image = image.repeat(1, 3, 1, 1)
        feats = self.net(image)[0]
        return {
            "keypoints": feats.keypoints[None],
            "scores": feats.keypoint_scores[None],
            "descriptors": feats.descriptors.t()[None],
        }
