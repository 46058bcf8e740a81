"""Nearest-neighbour descriptor matching (mutual check, ratio test, distance threshold)."""

from __future__ import annotations

from ..utils.base_model import BaseModel
from ..utils.device import resolve_device
from ..utils.nn import nn_match
from ..utils.nn_kernels import warm_up


class NearestNeighbor(BaseModel):
    """Brute-force nearest-neighbour matcher on L2-normalised descriptors.

    ``device``: where the similarities and top-k run (None: CUDA when available); the
    matches come back on that device (``match_features`` moves them to the CPU to store them).
    """

    default_conf = {
        "ratio_threshold": None,
        "distance_threshold": None,
        "do_mutual_check": True,
        "device": None,
    }
    required_inputs = ["descriptors0", "descriptors1"]

    def _init(self, conf: dict) -> None:
        self.device = resolve_device(conf["device"])
        if self.device.type == "cpu":
            warm_up()  # the compiled top-2: loaded here, not on the first pair

    def _forward(self, data: dict) -> dict:
        m0, s0 = nn_match(
            data["descriptors0"][0],
            data["descriptors1"][0],
            self.conf["ratio_threshold"],
            self.conf["distance_threshold"],
            self.conf["do_mutual_check"],
            device=self.device,
        )
        return {"matches0": m0[None], "matching_scores0": s0[None]}
