"""Constant-time lookup of the detected box under a point (box matching's candidate pairs).

A projected box can have IoU > 0.5 with a detected box only when they overlap by more than
half, and then (for convex boxes of comparable size) the projected box's centre lies inside the
detected one. A label map of image 1's boxes, rasterised on a coarse grid, gives that box for
any number of projected centres with one gather, instead of a KD-tree query per projection.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry.quads import quads_to_boxes
from .box_kernels import alone_boxes, lookup_labels, stack_box


class BoxIndex:
    """Label map of (M, 4, 2) quads: ``lookup(points) -> (P, layers) box indices or -1``.

    Overlapping boxes (a window inside a larger detection) get one label layer each where they
    overlap: a cell's layers hold the boxes covering it in increasing order, then -1; layers
    are added as the overlaps need them (``layers`` to start with).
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
        self.bounds = quads_to_boxes(q)  # (M, 4) x0, y0, x1, y1 of every quad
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
        # drawn there directly; any other is drawn apart, then stacked cell by cell
        alone = alone_boxes(p0, p1).tolist()
        first, drawn = labels[0], None
        for b, k in enumerate(ids.tolist()):
            if alone[b]:
                cv2.fillConvexPoly(first, pts[b], k)
                continue
            if drawn is None:
                drawn = np.full(labels.shape[1:], -1, np.int32)
            cv2.fillConvexPoly(drawn, pts[b], k)
            need = stack_box(labels, drawn, p0[b], p1[b], k)  # the first free layer of each cell
            if need > len(labels):
                more = np.full((need - len(labels),) + labels.shape[1:], -1, np.int32)
                labels = np.concatenate([labels, more])
                first = labels[0]
                stack_box(labels, drawn, p0[b], p1[b], k)
        self.labels = labels

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """(P, layers) indices of the boxes whose cells hold each (P, 2) point, -1 for none."""
        p = np.ascontiguousarray(points, np.float64).reshape(-1, 2)
        return lookup_labels(p, self.labels, np.asarray(self.origin, np.float64), self.cell)
