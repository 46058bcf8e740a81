"""LabelMeFacade reading: window boxes from colour label maps, the fixed split and a cache."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import logger

WINDOW_RGB = (0, 0, 128)
MIN_AREA = 30
NIGHT_TAG = "barcelona_spain_night"
SPLIT_PATH = Path(__file__).resolve().parent / "splits" / "labelmefacade_split.json"


def is_night(name: str) -> bool:
    """True for LabelMeFacade night images (name contains `barcelona_spain_night`)."""
    return NIGHT_TAG in name


def boxes_from_label_map(
    label_rgb: np.ndarray, color: tuple[int, int, int] = WINDOW_RGB, min_area: int = MIN_AREA
) -> np.ndarray:
    """Boxes (M,4) float32 xyxy of the 8-connected components of `color` with area >= min_area.

    Boxes are in the hloc pixel convention and cover whole pixels: a component spanning
    columns a..b gives x0 = a - 0.5, x1 = b + 0.5.
    """
    if label_rgb.ndim != 3 or label_rgb.shape[2] != 3:
        raise ValueError(f"label map must be (H, W, 3) RGB, got shape {label_rgb.shape}")
    mask = np.all(label_rgb == np.asarray(color, dtype=label_rgb.dtype), axis=2).astype(np.uint8)
    if not mask.any():
        return np.zeros((0, 4), np.float32)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    stats = stats[1:n]
    stats = stats[stats[:, cv2.CC_STAT_AREA] >= min_area]
    x, y = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    w, h = stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]
    boxes = np.stack([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5], axis=1)
    return boxes.astype(np.float32).reshape(-1, 4)


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as RGB uint8; raises a ValueError naming the file if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot decode image file (corrupt or unsupported): {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_label_boxes(path: Path) -> np.ndarray:
    """Window boxes (M,4) of a LabelMeFacade label PNG."""
    return boxes_from_label_map(read_rgb(path))


def list_dataset(root: Path) -> list[str]:
    """Sorted image stems that have both `images/NAME.jpg` and `labels/NAME.png` under root."""
    root = Path(root)
    if not (root / "images").is_dir() or not (root / "labels").is_dir():
        raise FileNotFoundError(f"{root} is not in LabelMeFacade layout (images/, labels/)")
    names = []
    for p in sorted((root / "images").iterdir()):
        if (
            p.suffix.lower() in (".jpg", ".jpeg", ".png")
            and (root / "labels" / f"{p.stem}.png").is_file()
        ):
            names.append(p.name)
    return names


def label_path(root: Path, image_name: str) -> Path:
    """Label PNG path of an image name in LabelMeFacade layout."""
    return Path(root) / "labels" / f"{Path(image_name).stem}.png"


def make_split(
    names: list[str], n_val_day: int = 77, night_val_every: int = 2, seed: int = 0
) -> dict[str, list[str]]:
    """Deterministic train/val split.

    Names are sorted; night images (sorted) go to val at indices 1, 3, 5, ... (every
    `night_val_every`-th, starting at 1) and to train otherwise; `n_val_day` day images are
    drawn for val by a numpy Generator seeded with `seed` over the sorted day names.
    """
    names = sorted(names)
    night = [n for n in names if is_night(n)]
    day = [n for n in names if not is_night(n)]
    val_night = night[1::night_val_every]
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(day), size=min(n_val_day, len(day)), replace=False))
    val_day = [day[i] for i in idx]
    val = sorted(val_day + val_night)
    vs = set(val)
    train = [n for n in names if n not in vs]
    return {"train": train, "val": val}


def load_split(path: Path = SPLIT_PATH) -> dict[str, list[str]]:
    """Load the committed LabelMeFacade split (JSON with `train` and `val` name lists)."""
    with open(path) as f:
        d = json.load(f)
    return {"train": d["train"], "val": d["val"]}


@dataclass
class Sample:
    """One cached image with its window boxes (in the cached image's pixels)."""

    name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    boxes: np.ndarray  # (M, 4) float32 xyxy
    scale: float  # cached size / original size
    classes: np.ndarray | None = None  # (M,) int64 indices into BOX_CLASSES (None: windows)
    labelled: tuple[int, ...] = (0,)  # classes this image's labels annotate
    complete: bool = True  # every window is labelled (SPB); LabelMeFacade's labels miss some


def load_samples(root: Path, names: list[str], max_side: int = 640) -> list[Sample]:
    """Decode images + label boxes, resized so the longer side is at most max_side."""
    from tqdm import tqdm

    out = []
    for name in tqdm(names, desc="loading LabelMeFacade", leave=False):
        img = read_rgb(Path(root) / "images" / name)
        boxes = read_label_boxes(label_path(root, name))
        h, w = img.shape[:2]
        s = min(1.0, max_side / max(h, w))
        if s < 1.0:
            img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
            boxes = (boxes + 0.5) * s - 0.5
        out.append(Sample(name, img, boxes.astype(np.float32), s, complete=False))
    logger.info(
        "loaded %d images, %d boxes from %s", len(out), sum(len(s.boxes) for s in out), root
    )
    return out
