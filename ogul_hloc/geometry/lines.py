"""Line segment detection with OpenCV's LSD."""

from __future__ import annotations

import cv2
import numpy as np

from .. import logger

_LSD_SCALE = 0.8  # OpenCV's default LSD scale

__all__ = ["detect_line_segments", "to_gray_uint8", "segment_lengths", "segment_midpoints"]


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """Convert an (H, W) or (H, W, 3|4) image of any numeric dtype to contiguous uint8 grey."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] in (3, 4):
            img = img[..., :3].astype(np.float32)
            img = img @ np.array([0.114, 0.587, 0.299], np.float32)  # BGR weights
        else:
            raise ValueError(f"Unsupported image shape {image.shape}")
    elif img.ndim != 2:
        raise ValueError(f"Unsupported image shape {image.shape}")
    if img.dtype != np.uint8:
        img = img.astype(np.float32)
        if img.size and np.nanmax(img) <= 1.0 + 1e-6:
            img = img * 255.0
        img = np.clip(np.nan_to_num(img), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def segment_lengths(segments: np.ndarray) -> np.ndarray:
    """Euclidean length of each (x1, y1, x2, y2, ...) segment."""
    s = np.asarray(segments, np.float64)
    return np.hypot(s[:, 2] - s[:, 0], s[:, 3] - s[:, 1])


def segment_midpoints(segments: np.ndarray) -> np.ndarray:
    """(N, 2) midpoints of segments."""
    s = np.asarray(segments, np.float64)
    return 0.5 * (s[:, 0:2] + s[:, 2:4])


def detect_line_segments(
    gray: np.ndarray, min_length: float = 20.0, nfa_scale: float = 10.0
) -> np.ndarray:
    """Detect LSD segments; returns float64 (N, 5) rows x1, y1, x2, y2, confidence.

    The confidence is ``nfa / (nfa + nfa_scale)`` with ``nfa = -log10(NFA)`` from LSD's
    advanced refinement (0.5 at nfa == nfa_scale). Segments shorter than ``min_length`` px
    are dropped. Degenerate images (blank, tiny) give an empty (0, 5) array.
    """
    g = to_gray_uint8(gray)
    empty = np.zeros((0, 5), np.float64)
    if g.shape[0] < 4 or g.shape[1] < 4:
        logger.warning("detect_line_segments: image %s too small, no segments", g.shape)
        return empty
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_ADV, _LSD_SCALE)
    lines, _, _, nfa = lsd.detect(g)
    if lines is None or len(lines) == 0:
        logger.info("detect_line_segments: no segments found in %s image", g.shape)
        return empty
    # LSD works on a 0.8x Gaussian-downscaled copy and maps back with x / 0.8, which shifts
    # hloc-convention coordinates (pixel centre = 0) by 0.5 - 0.5 / 0.8 = -0.125 px
    lines = lines.reshape(-1, 4).astype(np.float64) + (0.5 / _LSD_SCALE - 0.5)
    nfa = np.full(len(lines), nfa_scale) if nfa is None else np.asarray(nfa, np.float64).ravel()
    conf = np.clip(nfa, 0, None) / (np.clip(nfa, 0, None) + nfa_scale)
    seg = np.concatenate([lines, conf[:, None]], axis=1)
    seg = seg[segment_lengths(seg) >= min_length]
    return np.ascontiguousarray(seg)
