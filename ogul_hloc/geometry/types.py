"""Data types of the geometry layer shared by its modules (no logic beyond properties)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .vanishing import VanishingPoints

__all__ = ["SceneGeometry"]


@dataclass
class SceneGeometry:
    """Line segments, vanishing points and plane column labels of one image."""

    segments: np.ndarray  # (N, 5) x1, y1, x2, y2, confidence
    vps: VanishingPoints
    image_size: tuple[int, int]  # (W, H)
    columns: np.ndarray | None = None  # (W,) horizontal-VP index per column or -1
    K: np.ndarray | None = None
    conf: dict = field(default_factory=dict)

    @property
    def vertical_vp(self) -> int:
        """Index of the strongest vertical VP, or -1."""
        v = self.vps.vertical
        return int(v[np.argmax(self.vps.num_inliers[v])]) if len(v) else -1

    @property
    def ok(self) -> bool:
        """True when a vertical and at least one horizontal VP were found."""
        return self.vertical_vp >= 0 and len(self.vps.horizontal) > 0
