"""Per-image urban geometry: segments, vanishing points and plane columns."""

from __future__ import annotations

import numpy as np

from .. import logger
from .lines import detect_line_segments, to_gray_uint8
from .planes import segment_planes
from .types import SceneGeometry
from .vanishing import estimate_vanishing_points

__all__ = ["analyze_image", "default_geometry_conf"]


def default_geometry_conf() -> dict:
    """Default configuration of :func:`analyze_image` (sub-dicts: vp, planes)."""
    return {"min_length": 20.0, "vp": {}, "planes": {}}


def analyze_image(
    image: np.ndarray, K: np.ndarray | None = None, conf: dict | None = None
) -> SceneGeometry:
    """Detect segments, estimate/classify VPs and label plane columns of an image."""
    cfg = {**default_geometry_conf(), **(conf or {})}
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"analyze_image: invalid image of shape {img.shape}")
    gray = to_gray_uint8(img)
    size = (gray.shape[1], gray.shape[0])
    seg = detect_line_segments(gray, min_length=cfg["min_length"])
    vps = estimate_vanishing_points(seg, size, K=K, conf=cfg["vp"])
    geom = SceneGeometry(segments=seg, vps=vps, image_size=size, K=K, conf=cfg)
    geom.columns = segment_planes(geom, size, conf=cfg["planes"])
    if not geom.ok:
        logger.info(
            "analyze_image: %dx%d image, %d segments, VP kinds %s: no vertical+horizontal pair",
            size[0],
            size[1],
            len(seg),
            vps.kinds.tolist(),
        )
    return geom
