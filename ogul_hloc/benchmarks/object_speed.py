"""`ogul benchmark object-speed`: per-stage time of the object stage on a few images.

    ogul benchmark object-speed --images DIR [--num 3] [--conf windownet-aliked] [--long-side 1024]

Each image is resized to the given longer side; after a warm-up run (model loading, caches)
it times detection, geometry (lines, VPs, planes), VP alignment, detection on the rectified
planes, the dense descriptor map, the whole ``ObjectPipeline.process`` and the box pooling,
in wall and CPU seconds (one thread).
"""

from __future__ import annotations

import argparse
import copy
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..detect_objects import ObjectPipeline, confs
from ..detection.descriptors import describe_boxes
from ..geometry.scene import analyze_image
from ..utils.io import list_images, read_image
from ..utils.weights import add_weights_option


def time_image(
    image: np.ndarray, conf: Mapping[str, Any], long_side: int | None = 1024
) -> dict[str, float]:
    """Per-stage wall and CPU seconds of one image (resized to long_side), after a warm-up run."""
    if long_side is not None:
        h, w = image.shape[:2]
        s = long_side / max(h, w)
        image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    pipe = ObjectPipeline(conf)
    pipe.process(image)  # warm-up: model loading, caches
    res: dict[str, float] = {}

    def timed(key: str, fn: Callable[[], Any]) -> Any:
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        res[f"{key}_wall"] = time.perf_counter() - w0
        res[f"{key}_cpu"] = time.process_time() - c0
        return out

    boxes = timed("detect", lambda: pipe._detect(image))[0]
    geom = timed("geometry", lambda: analyze_image(image))
    timed("align", lambda: pipe._align(boxes, geom))
    rq = timed("rectified_detect", lambda: pipe._rectified(image, geom, "bench"))[0]
    dense = timed("dense_map", lambda: pipe.backbone(image))
    out = timed("total", lambda: pipe.process(image))
    timed("pooling", lambda: describe_boxes(image, out["boxes"], pipe.backbone, dense=dense))
    res.update(o_boxes=float(len(boxes)), r_boxes=float(len(rq)), boxes=float(len(out["boxes"])))
    res["detect_and_describe_cpu"] = res["detect_cpu"] + res["dense_map_cpu"] + res["pooling_cpu"]
    return res


def cli(argv: list[str] | None = None) -> list[dict[str, float]]:
    """Time the first --num images of --images and print one line per image."""
    p = argparse.ArgumentParser(prog="ogul benchmark object-speed", description=__doc__)
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--num", type=int, default=3)
    p.add_argument("--conf", default="windownet-aliked", choices=list(confs))
    add_weights_option(p, "folder holding aliked/ (or the box-descriptor weights file)")
    p.add_argument("--long-side", type=int, default=1024)
    a = p.parse_args(argv)
    conf = copy.deepcopy(confs[a.conf])
    if a.weights_dir is not None:
        conf["descriptor"]["weights"] = str(a.weights_dir)
    torch.set_num_threads(1)
    rows = []
    for name in list_images(a.images)[: a.num]:
        r = time_image(read_image(a.images / name), conf, a.long_side)
        print(name, " ".join(f"{k}={v:.3f}" for k, v in r.items()))
        rows.append(r)
    return rows
