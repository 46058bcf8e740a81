"""Figures of the urban geometry: segments coloured by VP, plane columns, rectified planes."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .planes import RectifiedPlane, rectify_planes
from .types import SceneGeometry

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_geometry"]


def plot_geometry(
    image: np.ndarray,
    geom: SceneGeometry,
    path: str | Path | None = None,
    planes: list[RectifiedPlane] | None = None,
    rgb: bool = False,
) -> Figure:
    """Figure: segments coloured by VP (grey: none), column plane labels, rectified planes.

    Colour images are taken as BGR (cv2.imread) unless ``rgb``; planes default to
    ``rectify_planes(image, geom, max_size=1024)``; saved to ``path`` when given.
    """
    import matplotlib.pyplot as plt

    img = np.asarray(image)
    if planes is None:
        planes = rectify_planes(img, geom, max_size=1024)
    n = 1 + len(planes)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 5), squeeze=False)
    axes = axes[0]
    flip = img.ndim == 3 and not rgb  # BGR -> RGB for display
    show = img[..., ::-1] if flip else img
    cmap = plt.get_cmap("tab10")
    ax = axes[0]
    ax.imshow(show, cmap="gray" if img.ndim == 2 else None)
    seg, lab = geom.segments, geom.vps.segment_labels
    if len(seg):
        from matplotlib.collections import LineCollection

        cols = np.array([cmap(k % 10) if k >= 0 else (0.6, 0.6, 0.6, 0.6) for k in lab])
        ax.add_collection(LineCollection(seg[:, :4].reshape(-1, 2, 2), colors=cols, lw=1.2))
    if geom.columns is not None and np.any(geom.columns >= 0):
        h = geom.image_size[1]
        band = np.array([cmap(k % 10) if k >= 0 else (0, 0, 0, 0) for k in geom.columns])
        ax.imshow(
            band[None], extent=(-0.5, len(band) - 0.5, h - 0.5, h - 0.5 - 0.03 * h), aspect="auto"
        )
    kinds = ["V" if k == 0 else "H" for k in geom.vps.kinds]
    ax.set_title(f"{len(seg)} segments, VPs " + " ".join(f"{i}:{k}" for i, k in enumerate(kinds)))
    ax.set_xlim(-0.5, geom.image_size[0] - 0.5)
    ax.set_ylim(geom.image_size[1] - 0.5, -0.5)
    ax.axis("off")
    for ax, p in zip(axes[1:], planes):
        r = p.image
        ax.imshow(r[..., ::-1] if flip else r, cmap="gray" if r.ndim == 2 else None)
        ax.set_title(f"plane VP {p.vp_ids[1]} (cols {p.columns[0]}-{p.columns[1]})")
        ax.axis("off")
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
        plt.close(fig)
    return fig
