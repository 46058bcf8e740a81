"""ALIKED local features (kornia): local weights file, $OGUL_WEIGHTS_DIR or kornia's download."""

from __future__ import annotations

from pathlib import Path

from ..utils.base_model import BaseModel
from ..utils.device import resolve_device
from ..utils.weights import check_aliked, load_aliked


class ALIKEDExtractor(BaseModel):
    """kornia ALIKED: keypoints, scores and 128-d descriptors, on ``device`` (None: CUDA when
    available; the outputs stay there until the features are stored)."""

    default_conf = {
        "model_name": "aliked-n16",
        "max_num_keypoints": 4096,
        "detection_threshold": 0.2,
        "nms_radius": 2,
        "weights": None,  # .pth file or folder; None: $OGUL_WEIGHTS_DIR/aliked or download
        "device": None,
    }
    required_inputs = ["image"]

    @classmethod
    def resolve_weights(cls, conf: dict, weights_dir: str | Path) -> dict:
        """Without weights of its own, the conf reads them from weights_dir/aliked."""
        if conf.get("weights") is None:
            conf["weights"] = str(Path(weights_dir) / "aliked")
        return conf

    @classmethod
    def check_weights(cls, conf: dict) -> None:
        """Fail before any image is read when the conf's weights cannot be had."""
        conf = {**cls.default_conf, **conf}
        check_aliked(conf["model_name"], conf["weights"])

    def _init(self, conf: dict) -> None:
        self.net = load_aliked(
            conf["model_name"],
            conf["weights"],
            max_num_keypoints=conf["max_num_keypoints"],
            detection_threshold=conf["detection_threshold"],
            nms_radius=conf["nms_radius"],
        )
        self.device = resolve_device(conf["device"])
        self.net = self.net.to(self.device)

    def _forward(self, data: dict) -> dict:
        image = data["image"].to(self.device)
        if image.shape[1] == 1:
            image = image.repeat(1, 3, 1, 1)
        feats = self.net(image)[0]
        return {
            "keypoints": feats.keypoints[None],
            "scores": feats.keypoint_scores[None],
            "descriptors": feats.descriptors.t()[None],
        }
