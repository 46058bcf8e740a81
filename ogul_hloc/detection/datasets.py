"""Labelled boxes with classes from LabelMeFacade label maps and YOLO label files (SPB facades).

Class indices are those of ``utils.classes.BOX_CLASSES`` (window, door, sign, arch).
LabelMeFacade labels windows and doors only; SPB's YOLO classes map 0 window, 4 window covered
by an advert -> window, 5 -> door, 3 signboard -> sign, 2 -> arch; 1 (cantilever) is dropped.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .. import logger
from ..utils.classes import BOX_CLASSES, class_index
from .labelme import MIN_AREA, Sample, boxes_from_label_map, read_rgb

LMF_COLOURS = {"window": (0, 0, 128), "door": (128, 128, 0)}
LMF_FACADE_COLOURS = ((128, 0, 0), (0, 0, 128), (128, 128, 0))  # building, window, door
SPB_CLASS_MAP = {0: "window", 4: "window", 5: "door", 3: "sign", 2: "arch"}  # 1 dropped
FORMATS = ("labelme", "yolo")
IMAGE_EXTS = (".jpg", ".jpeg", ".png")


def labelled_classes(fmt: str) -> tuple[int, ...]:
    """Indices of the classes a label format annotates (others are unknown, not absent)."""
    names = LMF_COLOURS if fmt == "labelme" else set(SPB_CLASS_MAP.values())
    return tuple(i for i, n in enumerate(BOX_CLASSES) if n in names)


def labelme_class_boxes(label_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (M,4) and class indices (M,) of a LabelMeFacade label map (windows, doors)."""
    bs, cs = [], []
    for name, colour in LMF_COLOURS.items():
        b = boxes_from_label_map(label_rgb, colour, MIN_AREA)
        bs.append(b)
        cs.append(np.full(len(b), class_index(name), np.int64))
    return np.concatenate(bs).astype(np.float32).reshape(-1, 4), np.concatenate(cs)


def read_yolo_boxes(path: Path, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (M,4) xyxy in pixels (hloc convention) and mapped class indices of a YOLO file."""
    path = Path(path)
    try:
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
        a = np.array(rows, np.float64).reshape(-1, 5)
    except ValueError as e:
        raise ValueError(f"malformed YOLO label file {path}: {e}") from None
    if len(a) and (np.any(a[:, 1:] < -0.01) or np.any(a[:, 1:] > 1.01)):
        raise ValueError(f"YOLO label file {path}: coordinates outside [0, 1]")
    raw = a[:, 0].astype(np.int64)
    keep = np.isin(raw, list(SPB_CLASS_MAP))
    a, raw = a[keep], raw[keep]
    cls = np.array([class_index(SPB_CLASS_MAP[int(c)]) for c in raw], np.int64)
    cx, cy, bw, bh = a[:, 1] * width, a[:, 2] * height, a[:, 3] * width, a[:, 4] * height
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1) - 0.5
    return boxes.astype(np.float32).reshape(-1, 4), cls


def label_file(labels_dir: Path, stem: str, fmt: str) -> Path:
    """The label file of an image stem in a labels folder."""
    return Path(labels_dir) / f"{stem}.{'png' if fmt == 'labelme' else 'txt'}"


def read_labels(
    label_path: Path, fmt: str, image_shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes and class indices of one label file of format ``fmt`` ('labelme' or 'yolo')."""
    if fmt == "labelme":
        return labelme_class_boxes(read_rgb(label_path))
    if fmt == "yolo":
        return read_yolo_boxes(label_path, image_shape[1], image_shape[0])
    raise ValueError(f"unknown label format {fmt!r}; known: {', '.join(FORMATS)}")


def facade_mask(label_path: Path, fmt: str, boxes: np.ndarray, shape: tuple) -> np.ndarray:
    """Boolean (H,W) facade mask: LabelMeFacade building/window/door pixels, or (YOLO) the
    convex hull of all labelled boxes (cantilevers included)."""
    h, w = shape[:2]
    if fmt == "labelme":
        lab = read_rgb(label_path)
        m = np.zeros(lab.shape[:2], bool)
        for c in LMF_FACADE_COLOURS:
            m |= np.all(lab == np.asarray(c, lab.dtype), axis=2)
        return m
    a = np.array(
        [ln.split() for ln in Path(label_path).read_text().splitlines() if ln.strip()], np.float64
    ).reshape(-1, 5)
    m = np.zeros((h, w), np.uint8)
    if len(a):
        cx, cy, bw, bh = a[:, 1] * w, a[:, 2] * h, a[:, 3] * w, a[:, 4] * h
        pts = np.concatenate(
            [np.stack([cx + sx * bw / 2, cy + sy * bh / 2], 1) for sx in (-1, 1) for sy in (-1, 1)]
        )
        hull = cv2.convexHull(pts.astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(m, hull, 1)
    return m.astype(bool)


def list_labelled(images_dir: Path, labels_dir: Path, fmt: str) -> list[str]:
    """Sorted image file names that have a label file of format ``fmt``."""
    images_dir, labels_dir = Path(images_dir), Path(labels_dir)
    return [
        p.name
        for p in sorted(images_dir.iterdir())
        if p.suffix.lower() in IMAGE_EXTS and label_file(labels_dir, p.stem, fmt).is_file()
    ]


def load_class_samples(
    root: Path, stems: list[str], fmt: str, max_side: int = 640, desc: str = "loading"
) -> list[Sample]:
    """Decode images + class boxes of a dataset root (images/, labels/), resized to max_side."""
    from tqdm import tqdm

    root = Path(root)
    by_stem = {p.stem: p for p in (root / "images").iterdir() if p.suffix.lower() in IMAGE_EXTS}
    known = labelled_classes(fmt)
    full = fmt != "labelme"  # LabelMeFacade leaves windows unlabelled
    out = []
    for stem in tqdm(stems, desc=desc, leave=False):
        if stem not in by_stem:
            raise FileNotFoundError(f"image {stem} not found in {root / 'images'}")
        img = read_rgb(by_stem[stem])
        boxes, cls = read_labels(label_file(root / "labels", stem, fmt), fmt, img.shape)
        h, w = img.shape[:2]
        s = min(1.0, max_side / max(h, w))
        if s < 1.0:
            img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
            boxes = (boxes + 0.5) * s - 0.5
        out.append(Sample(by_stem[stem].name, img, boxes.astype(np.float32), s, cls, known, full))
    logger.info(
        "loaded %d images, %d boxes from %s", len(out), sum(len(x.boxes) for x in out), root
    )
    return out
