"""Figures of box matches (coloured by homography) and feature matches (guided vs NN)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from ..utils.image import as_rgb

if TYPE_CHECKING:
    from matplotlib.axes import Axes

SOURCE_COLORS = {1: ("tab:green", "guided"), 2: ("tab:blue", "additional NN"), 0: ("0.5", "other")}


def _pair_figure(
    img0: np.ndarray, img1: np.ndarray, dpi: int = 100, gap: int = 10
) -> tuple[Figure, Axes, float]:
    """One axes with both images side by side; returns (fig, ax, x offset of image 1)."""
    a, b = as_rgb(img0, convert=True), as_rgb(img1, convert=True)
    h = max(a.shape[0], b.shape[0])
    canvas = np.full((h, a.shape[1] + gap + b.shape[1], 3), 255, np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] + gap :] = b
    fig, ax = plt.subplots(figsize=(12, 12 * h / canvas.shape[1] + 0.5), dpi=dpi)
    ax.imshow(canvas)
    ax.set_axis_off()
    fig.tight_layout()
    return fig, ax, float(a.shape[1] + gap)


def _save(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    return fig


def plot_box_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    quads0: np.ndarray,
    quads1: np.ndarray,
    box_pairs: np.ndarray,
    path: str | Path | None = None,
) -> Figure:
    """All boxes in grey; matched box pairs outlined and joined, one colour per homography."""
    fig, ax, dx = _pair_figure(img0, img1)
    quads0 = np.asarray(quads0, np.float64).reshape(-1, 4, 2)
    quads1 = np.asarray(quads1, np.float64).reshape(-1, 4, 2) + [dx, 0]
    grey = PolyCollection(list(quads0) + list(quads1), facecolors="none", edgecolors="0.6", lw=0.8)
    ax.add_collection(grey)
    box_pairs = np.asarray(box_pairs, np.int64).reshape(-1, 3)
    if len(box_pairs):
        colors = plt.get_cmap("tab10")(box_pairs[:, 2] % 10)
        b0, b1 = box_pairs[:, 0], box_pairs[:, 1]
        polys = list(quads0[b0]) + list(quads1[b1])
        ax.add_collection(
            PolyCollection(
                polys, facecolors="none", edgecolors=np.concatenate([colors, colors]), lw=2
            )
        )
        segs = np.stack([quads0[b0].mean(1), quads1[b1].mean(1)], 1)
        ax.add_collection(LineCollection(segs, colors=colors, lw=1, alpha=0.8))
    n_h = len(np.unique(box_pairs[:, 2])) if len(box_pairs) else 0
    fig.suptitle(f"{len(box_pairs)} box pairs, {n_h} homographies")
    return _save(fig, path)


def plot_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    kp0: np.ndarray,
    kp1: np.ndarray,
    matches: np.ndarray,
    color_by: np.ndarray | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Feature matches as lines between the images; matches0 (N0,) or (M,2) pairs.

    ``color_by`` (N0,) match source (0 none / 1 guided / 2 additional) colours the lines.
    """
    fig, ax, dx = _pair_figure(img0, img1)
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2) + [dx, 0]
    matches = np.asarray(matches)
    if matches.ndim == 1:
        i0 = np.nonzero(matches >= 0)[0]
        pairs = np.stack([i0, matches[i0]], 1).astype(np.int64)
    else:
        pairs = matches.reshape(-1, 2).astype(np.int64)
    src = np.ones(len(pairs), np.int64) if color_by is None else np.asarray(color_by)[pairs[:, 0]]
    title = []
    for s, (color, label) in SOURCE_COLORS.items():
        sel = src == s
        if not sel.any():
            continue
        title.append(f"{int(sel.sum())} {label}")
        segs = np.stack([kp0[pairs[sel, 0]], kp1[pairs[sel, 1]]], 1)
        ax.add_collection(LineCollection(segs, colors=color, lw=0.5, alpha=0.7, label=label))
        ax.scatter(*segs.reshape(-1, 2).T, s=2, c=color)
    if title:
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(", ".join(title) if title else "no matches")
    return _save(fig, path)
