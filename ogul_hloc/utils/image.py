"""Image helpers: RGB conversion and resizing (used by the detectors, descriptors and figures)."""

from __future__ import annotations

import cv2
import numpy as np


def as_rgb(image: np.ndarray, convert: bool = False) -> np.ndarray:
    """An (H,W,3) uint8 RGB image from a grey, RGB or RGBA one.

    A non-uint8 image raises TypeError, or with ``convert`` is scaled (values <= 1 taken as
    [0, 1]) and clipped to uint8.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 and not convert:
        raise TypeError(f"expected a uint8 image, got dtype {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    elif image.ndim == 3 and image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
    if image.dtype != np.uint8:
        image = np.clip(image * (255.0 if image.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return image


def resize_max(image: np.ndarray, max_side: int | None) -> np.ndarray:
    """Downscale (INTER_AREA) so the longer side is at most max_side; smaller images unchanged."""
    h, w = image.shape[:2]
    if max_side is None or max(h, w) <= max_side:
        return image
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def resize_to(image: np.ndarray, long_side: float | None) -> tuple[np.ndarray, float]:
    """Resize so the longer side is `long_side` (None: unchanged); returns image and factor."""
    h, w = image.shape[:2]
    if long_side is None:
        return image, 1.0
    f = float(long_side) / max(h, w)
    if abs(f - 1.0) < 1e-6:
        return image, 1.0
    nw, nh = max(1, round(w * f)), max(1, round(h * f))
    interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, (nw, nh), interpolation=interp), f


def unscale_boxes(boxes: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Map xyxy boxes from a resized image back (pixel-centre convention)."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4).copy()
    b[:, [0, 2]] = (b[:, [0, 2]] + 0.5) / fx - 0.5
    b[:, [1, 3]] = (b[:, [1, 3]] + 0.5) / fy - 0.5
    return b
