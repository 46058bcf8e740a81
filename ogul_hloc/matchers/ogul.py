"""OGuL matcher: object-guided feature matching as an hloc-style matcher (conf name ``ogul``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .. import logger
from ..ogul.box_kernels import warm_up
from ..ogul.conf import default_conf as ogul_conf
from ..ogul.conf import flat_conf, resolve_conf
from ..ogul.match import SOURCE_NONE, evidence_ranker, match_ogul
from ..ogul.verify import EvidenceCache, EvidenceRanker
from ..ogul.verify_kernels import warm_up as warm_up_verification
from ..utils.base_model import BaseModel
from ..utils.lru import ByteLRU
from ..utils.nn_kernels import warm_up as warm_up_top2

# per-process (per-worker) bound of the object cache: an image's objects are a few to ~100 KB
DEFAULT_OBJECT_BYTES = 64 << 20

# the adapter's own keys, beside ``ogul.conf.default_conf``'s
ADAPTER_CONF = {
    "objects": None,  # object store (objects.h5); objects0 / objects1 in the data take precedence
    "images": None,  # image root (like ``objects``): images add evidence; None: features only
    "return_diagnostics": True,  # add the ``diagnostics`` arrays to the output
}


class OGuL(BaseModel):
    """Object-Guided Local feature matching, a drop-in for NN matching: ``ogul.match_ogul``
    on hloc data dicts, with the boxes from an object store and the images from a root.

    The conf is ``ogul.conf.default_conf`` (grouped, or its flat keys) plus ``ADAPTER_CONF``;
    ``self.conf`` holds it in the flat spelling (``ogul.conf.flat_conf``), the one presets use
    and matches stores fingerprint. The output has ``matches0``, ``matching_scores0``,
    ``diagnostics`` (``match_ogul``'s, stored as ``ogul_*`` datasets next to ``matches0``; with
    ``return_diagnostics``) and ``timings`` (seconds per stage; not stored). Guarantee: the
    matches always contain every NN-ratio match (ALIKED conf: every mutual NN match), and a pair
    with no kept box homography gets exactly NN's matches.
    """

    default_conf = flat_conf(None, {**ADAPTER_CONF, **ogul_conf})
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]
    store_inputs = ("objects", "images")  # boxes (needed); image evidence (optional)
    # per-keypoint diagnostics of image 0 and their value for a keypoint left out of matching
    keypoint_diagnostics = {"match_source": SOURCE_NONE, "match_homography": -1}

    def __init__(self, conf: dict | None = None) -> None:
        conf = {k: v for k, v in (conf or {}).items() if k != "name"}
        super().__init__(flat_conf(conf, {**ADAPTER_CONF, **ogul_conf}))

    def _init(self, conf: dict) -> None:
        self.match_conf = resolve_conf({k: v for k, v in conf.items() if k not in ADAPTER_CONF})
        self.evidence_cache = EvidenceCache()
        self.object_cache = ByteLRU(1 << 16, DEFAULT_OBJECT_BYTES)  # (store, name) -> objects
        warm_up()  # the box stage's compiled kernels: loaded here, not on the first pair
        warm_up_verification()  # and verification's
        warm_up_top2()  # and the CPU top-2 of the similarity
        nn = self.match_conf["nn"]
        if not nn["additional_matches"] and (nn["keep_confident_nn"] or nn["keep_mutual_nn"]):
            # kept NN matches are additional matches: without them only guided matches remain
            logger.debug("OGuL: additional_matches off, so no NN match is kept before guided ones")

    def _names(self, data: dict) -> tuple:
        """The pair's image names (None where the data has none)."""
        names = [data.get(f"name{i}") for i in (0, 1)]
        return tuple(n[0] if isinstance(n, (list, tuple)) else n for n in names)

    def _objects(self, data: dict, i: int) -> dict[str, np.ndarray]:
        """Image i's objects: the data dict's, or read from the object store (once per image
        and process: each call gets its own copy of the cached arrays)."""
        key = f"objects{i}"
        if key in data and data[key] is not None:
            return data[key]
        path, name = self.conf["objects"], self._names(data)[i]
        if path is None or name is None:
            raise ValueError(
                f"OGuL needs boxes for image {name!r}: set conf['objects'] to an object store "
                f"or pass '{key}' in the data dict."
            )
        from ..utils.io import read_objects

        key = (str(path), name)
        if key in self.object_cache:
            objects = self.object_cache.get(key)
        else:
            objects = read_objects(path, name)
            self.object_cache.put(key, objects)  # (not kept if larger than the whole cache)
        return {k: _copy(v) for k, v in objects.items()}

    def _inputs(self, data: dict) -> dict:
        """``match_ogul``'s inputs from a data dict (batch size 1)."""
        names = self._names(data)
        feats = [
            {k: torch.as_tensor(data[f"{k}{i}"])[0] for k in ("keypoints", "descriptors")}
            for i in (0, 1)
        ]
        images = None
        root, scale = self.conf["images"], self.conf["verify_image_scale"]
        if root is not None and None not in names:
            cache = self.evidence_cache
            images = tuple((lambda n=n: cache.get(root, n, scale)) for n in names)
        return {
            "features0": feats[0],
            "features1": feats[1],
            "objects0": self._objects(data, 0),
            "objects1": self._objects(data, 1),
            "images": images,
            "conf": self.match_conf,
            "names": names,
        }

    def _forward(self, data: dict) -> dict:
        res = match_ogul(**self._inputs(data))
        diagnostics = res["diagnostics"]
        out = {"matches0": res["matches0"][None], "matching_scores0": res["matching_scores0"][None]}
        out["timings"] = diagnostics.pop("timings")
        if self.conf["return_diagnostics"]:
            out["diagnostics"] = diagnostics
        return out

    def evidence_ranker(self, data: dict) -> EvidenceRanker:
        """The evidence score (verification z) of box sets of one pair, from its data dict."""
        return evidence_ranker(**self._inputs(data))


def _copy(value: Any) -> Any:
    """A copy of a cached object-store value (array or attrs dict), for a caller to own."""
    return value.copy() if isinstance(value, (np.ndarray, dict)) else value
