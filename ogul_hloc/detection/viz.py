"""Figure of an image's boxes in the object store, coloured by source (O / OA / R / RA)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from ..utils import io

SOURCE_NAMES = {v: k for k, v in io.BOX_SOURCES.items()}
SOURCE_COLOURS = {"O": "tab:blue", "OA": "tab:green", "R": "tab:orange", "RA": "tab:red"}


def plot_objects(
    image: np.ndarray | str | Path,
    objects: Mapping[str, np.ndarray] | str | Path,
    name: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Draw the boxes of one image coloured by source (O/OA/R/RA); save to path if given."""
    if isinstance(image, (str, Path)):
        image = io.read_image(image)
    if isinstance(objects, (str, Path)):
        if name is None:
            raise ValueError("plot_objects: give the image name to read from the object store")
        objects = io.read_objects(objects, name)
    quads = np.asarray(objects["boxes"]).reshape(-1, 4, 2)
    src = np.asarray(objects.get("box_source", np.zeros(len(quads), np.uint8)))
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1)), dpi=100)
    ax.imshow(image)
    for q, s in zip(quads, src):
        colour = SOURCE_COLOURS[SOURCE_NAMES.get(int(s), "O")]
        ax.add_patch(Polygon(q, closed=True, fill=False, edgecolor=colour, linewidth=1.2))
    present = sorted({SOURCE_NAMES.get(int(s), "O") for s in src}, key=lambda k: io.BOX_SOURCES[k])
    handles = [
        Line2D(
            [0],
            [0],
            color=SOURCE_COLOURS[k],
            label=f"{k} ({int((src == io.BOX_SOURCES[k]).sum())})",
        )
        for k in present
    ]
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(f"{name or ''} {len(quads)} boxes".strip())
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(str(path))
        plt.close(fig)
    return fig
