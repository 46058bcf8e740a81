"""Constant-time lookup of the detected box under a point (box matching's candidate pairs).

A projected box can have IoU > 0.5 with a detected box only when they overlap by more than
half, and then (for convex boxes of comparable size) the projected box's centre lies inside the
detected one. A label map of image 1's boxes, rasterised on a coarse grid, gives that box for
any number of projected centres with one gather, instead of a KD-tree query per projection.
"""

from __future__ import annotations

import cv2
import numpy as np

from .box_kernels import lookup_labels


class BoxIndex:
    """Label map of (M, 4, 2) quads: ``lookup(points) -> (P, layers) box indices or -1``.

    Overlapping boxes (a window inside a larger detection) get one label layer each where they
    overlap: layers are added as the overlaps need them (``layers`` to start with).
    """

    def __init__(
        self,
        quads: np.ndarray,
        valid: np.ndarray | None = None,
        cell: float = 2.0,
        layers: int = 3,
    ):
        q = np.asarray(quads, np.float64).reshape(-1, 4, 2)
        valid = np.ones(len(q), bool) if valid is None else np.asarray(valid, bool)
        ids = np.nonzero(valid & np.isfinite(q).all((1, 2)))[0]
        self.cell = float(cell)
        if len(ids) == 0:
            self.origin, self.labels = np.zeros(2), -np.ones((1, 1, 1), np.int32)
            return
        lo, hi = q[ids].reshape(-1, 2).min(0), q[ids].reshape(-1, 2).max(0)
        self.origin = np.floor(lo) - self.cell
        size = np.ceil((hi - self.origin) / self.cell).astype(int) + 2
        labels = np.full((layers, size[1], size[0]), -1, np.int32)
        pts = np.round((q[ids] - self.origin) / self.cell).astype(np.int32)  # (B, 4, 2) cells
        p0, p1 = pts.min(1), pts.max(1) + 1
        # a box whose cell bounds meet no earlier box's lies on free cells of layer 0: it is
        # drawn there directly (the same cells as through its own mask)
        meets = (p0[:, None, 0] < p1[None, :, 0]) & (p0[None, :, 0] < p1[:, None, 0])
        meets &= (p0[:, None, 1] < p1[None, :, 1]) & (p0[None, :, 1] < p1[:, None, 1])
        alone = ~np.tril(meets, -1).any(1)
        for b, k in enumerate(ids):
            if alone[b]:
                cv2.fillConvexPoly(labels[0], pts[b], int(k))
                continue
            (x0, y0), (x1, y1) = p0[b], p1[b]
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillConvexPoly(mask, pts[b] - p0[b], 1)
            mask = mask.view(bool)
            layer = 0
            while True:  # the first free layer of each cell
                if layer == len(labels):
                    labels = np.concatenate([labels, np.full_like(labels[:1], -1)])
                crop = labels[layer, y0:y1, x0:x1]
                free = crop < 0
                if free.all() or not (mask & ~free).any():  # every cell of the box is free here
                    crop[mask] = k
                    break
                free &= mask
                crop[free] = k
                mask &= ~free
                layer += 1
        self.labels = labels

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """(P, layers) indices of the boxes whose cells hold each (P, 2) point, -1 for none."""
        p = np.ascontiguousarray(points, np.float64).reshape(-1, 2)
        return lookup_labels(p, self.labels, np.asarray(self.origin, np.float64), self.cell)
