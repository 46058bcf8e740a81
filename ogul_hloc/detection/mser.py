"""Learning-free window detector: rectangles from MSER regions (grey + inverted grey).

Regions are filtered by rectangularity (region area / bounding-box area), aspect ratio and
size, and scored by rectangularity, contrast with a surrounding ring and alignment with
similar regions (windows come in rows and columns). No weights.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..utils.image import resize_to, unscale_boxes

# operating threshold chosen on the LabelMeFacade validation split (max F2, ×1+×2)
MSER_THRESHOLD = 0.77


def _box_means(integral: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum and pixel count inside integer boxes (x0,y0,x1,y1 exclusive) from an integral image."""
    x0, y0, x1, y1 = boxes.T
    s = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    n = np.maximum((x1 - x0) * (y1 - y0), 1)
    return s, n


class MserDetector:
    """MSER rectangles scored by rectangularity, ring contrast and row/column alignment."""

    name = "mser"

    def __init__(
        self,
        score_threshold: float = MSER_THRESHOLD,
        base_size: int | None = 512,
        delta: int = 4,
        min_rect: float = 0.6,
        max_aspect: float = 4.0,
        min_size: int = 5,
        max_area_frac: float = 0.03,
        max_candidates: int = 1500,
    ):
        self.score_threshold = float(score_threshold)
        self.base_size = base_size
        self.delta = delta
        self.min_rect = min_rect
        self.max_aspect = max_aspect
        self.min_size = min_size
        self.max_area_frac = max_area_frac
        self.max_candidates = max_candidates

    def detect_single(
        self, image: np.ndarray, scale: float, min_score: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (M,4) and scores (M,) of one scale, in input-image pixels."""
        h, w = image.shape[:2]
        long_side = None if self.base_size is None else self.base_size * scale
        img, _ = resize_to(image, long_side)
        ih, iw = img.shape[:2]
        empty = np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
        if min(ih, iw) < 16:
            return empty
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        max_area = int(self.max_area_frac * ih * iw)
        min_area = self.min_size * self.min_size
        mser = cv2.MSER_create(delta=self.delta, min_area=min_area, max_area=max(max_area, 60))
        rects, areas = [], []
        for g in (grey, 255 - grey):
            regions, bbs = mser.detectRegions(g)
            if len(bbs):
                rects.append(np.asarray(bbs, np.int64).reshape(-1, 4))
                areas.append(np.fromiter((len(r) for r in regions), np.int64, len(regions)))
        if not rects:
            return empty
        r = np.concatenate(rects)  # x, y, w, h
        area = np.concatenate(areas).astype(np.float64)
        bw, bh = r[:, 2].astype(np.float64), r[:, 3].astype(np.float64)
        rect = area / np.maximum(bw * bh, 1)
        aspect = np.maximum(bw / np.maximum(bh, 1), bh / np.maximum(bw, 1))
        ok = (
            (rect >= self.min_rect)
            & (aspect <= self.max_aspect)
            & (bw >= self.min_size)
            & (bh >= self.min_size)
            & (bw * bh <= max_area)
        )
        r, rect, bw, bh = r[ok], rect[ok], bw[ok], bh[ok]
        if len(r) == 0:
            return empty
        # contrast between the box and a ring of 1/4 its size around it (integral image)
        integral = cv2.integral(grey.astype(np.float64))
        inner = np.stack([r[:, 0], r[:, 1], r[:, 0] + r[:, 2], r[:, 1] + r[:, 3]], 1)
        mx = np.maximum(r[:, 2] // 4, 2)
        my = np.maximum(r[:, 3] // 4, 2)
        outer = np.stack(
            [inner[:, 0] - mx, inner[:, 1] - my, inner[:, 2] + mx, inner[:, 3] + my], 1
        )
        outer[:, [0, 2]] = outer[:, [0, 2]].clip(0, iw)
        outer[:, [1, 3]] = outer[:, [1, 3]].clip(0, ih)
        si, ni = _box_means(integral, inner)
        so, no = _box_means(integral, outer)
        ring = (so - si) / np.maximum(no - ni, 1)
        contrast = np.clip(np.abs(si / ni - ring) / 40.0, 0, 1)
        # keep the best candidates before the quadratic alignment term
        if len(r) > self.max_candidates:
            top = np.argsort(-(rect * (0.5 + 0.5 * contrast)), kind="stable")[: self.max_candidates]
            r, rect, bw, bh, contrast = r[top], rect[top], bw[top], bh[top], contrast[top]
        # alignment: similar-sized regions sharing a row (y centre) or a column (x centre)
        cx, cy = r[:, 0] + bw / 2, r[:, 1] + bh / 2
        sim = (np.abs(np.log(bw[:, None] / bw[None])) < 0.3) & (
            np.abs(np.log(bh[:, None] / bh[None])) < 0.3
        )
        row = np.abs(cy[:, None] - cy[None]) < 0.25 * bh[:, None]
        col = np.abs(cx[:, None] - cx[None]) < 0.25 * bw[:, None]
        far = (np.abs(cx[:, None] - cx[None]) > bw[:, None]) | (
            np.abs(cy[:, None] - cy[None]) > bh[:, None]
        )
        n_al = (sim & (row | col) & far).sum(1)
        align = np.clip(n_al / 3.0, 0, 1)
        score = rect * (0.2 + 0.4 * contrast + 0.4 * align)
        keep = score >= min_score
        boxes = np.stack(
            [r[:, 0] - 0.5, r[:, 1] - 0.5, r[:, 0] + r[:, 2] - 0.5, r[:, 1] + r[:, 3] - 0.5], 1
        )[keep]
        boxes = unscale_boxes(boxes, iw / w, ih / h)
        return boxes.astype(np.float32), score[keep].astype(np.float32)
