"""Parsers of external (axis-aligned) object detections, to import into an object store.

Formats:

- ``coco``: COCO-style JSON ``{"images": [{"id", "file_name"}], "annotations": [{"image_id",
  "bbox": [x, y, w, h], "score", "category_id"}], "categories": [{"id", "name"}]}``; images
  listed without annotations get an empty group.
- ``txt``: one file with lines ``name x0 y0 x1 y1 [score] [class]`` (``#`` comments allowed).
- ``dir``: a folder of per-image text files with lines ``x0 y0 x1 y1 [score] [class]``; the
  file for ``db/0001.png`` is ``db/0001.txt`` or ``db/0001.png.txt``.

A class is a name of ``utils.classes.BOX_CLASSES`` (window, door, sign, arch); a detection
without one is a window.

``detect_objects.import_detections`` adjusts, describes and stores them.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..utils.classes import WINDOW, class_index

# per image: boxes (M,4) xyxy, scores (M,), classes (M,) int64 (indices into BOX_CLASSES)
Detections = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]


def _pack(d: Mapping[str, list]) -> Detections:
    out: Detections = {}
    for name, rows in d.items():
        arr = np.asarray(rows, np.float64).reshape(-1, 6)
        out[name] = (
            arr[:, :4].astype(np.float32),
            arr[:, 4].astype(np.float32),
            arr[:, 5].astype(np.int64),
        )
    return out


def _class_of(name: str, where: str) -> int:
    """Index of a class name, or a ValueError naming where it was read."""
    try:
        return class_index(name)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def _is_number(text: str) -> bool:
    """Whether text parses as a float."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_row(values: list[str], where: str) -> list[float]:
    cls = WINDOW
    if len(values) == 6 or (len(values) == 5 and not _is_number(values[-1])):
        cls, values = _class_of(values[-1].lower(), where), values[:-1]
    if len(values) not in (4, 5):
        raise ValueError(
            f"{where}: expected 'x0 y0 x1 y1 [score] [class]', got {' '.join(values)!r}"
        )
    try:
        row = [float(v) for v in values]
    except ValueError as e:
        raise ValueError(f"{where}: non-numeric box {' '.join(values)!r}") from e
    return (row + [1.0] if len(row) == 4 else row) + [float(cls)]


def read_coco(path: str | Path) -> Detections:
    """Boxes (M,4 xyxy), scores and classes per image file_name from a COCO-style JSON.

    An annotation's class is its ``category_id``'s name in ``categories`` (or a
    ``category`` name); without either it is a window.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"Detections file is not valid JSON: {path}: {e}") from e
    if not isinstance(data, dict) or "images" not in data:
        raise ValueError(f"COCO detections need an 'images' list: {path}")
    id_to_name = {}
    for im in data["images"]:
        if "id" not in im or "file_name" not in im:
            raise ValueError(f"COCO image entry without 'id'/'file_name' in {path}: {im}")
        id_to_name[im["id"]] = str(im["file_name"]).replace("\\", "/")
    categories = {c.get("id"): str(c.get("name", "")) for c in data.get("categories", []) or []}
    rows: dict[str, list] = {n: [] for n in id_to_name.values()}
    unknown_ids = set()
    for ann in data.get("annotations", []):
        iid = ann.get("image_id")
        if iid not in id_to_name:
            unknown_ids.add(iid)
            continue
        bbox = ann.get("bbox")
        if bbox is None or len(bbox) != 4:
            raise ValueError(f"COCO annotation without a 4-value 'bbox' in {path}: {ann}")
        x, y, w, h = (float(v) for v in bbox)
        cls = WINDOW
        if "category" in ann:
            cls = _class_of(str(ann["category"]), str(path))
        elif "category_id" in ann and categories:
            if ann["category_id"] not in categories:
                raise ValueError(f"COCO annotation of unknown category_id in {path}: {ann}")
            cls = _class_of(categories[ann["category_id"]], str(path))
        score = float(ann.get("score", 1.0))
        rows[id_to_name[iid]].append([x, y, x + w, y + h, score, float(cls)])
    if unknown_ids:
        raise ValueError(
            f"COCO annotations in {path} refer to unknown image ids {sorted(unknown_ids)[:10]}"
        )
    return _pack(rows)


def read_txt(path: str | Path) -> Detections:
    """Boxes, scores and classes from one text file of lines 'name x0 y0 x1 y1 [score] [class]'."""
    path = Path(path)
    rows: dict[str, list] = defaultdict(list)
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        rows[parts[0]].append(_parse_row(parts[1:], f"{path}:{i}"))
    return _pack(rows)


def read_txt_dir(path: str | Path, image_names: Iterable[str]) -> Detections:
    """Boxes, scores and classes from a folder of per-image files 'x0 y0 x1 y1 [score] [class]'."""
    path = Path(path)
    names = list(image_names)
    by_key = {}
    for n in names:
        by_key[n] = n
        by_key.setdefault(str(Path(n).with_suffix("")), n)
    rows: dict[str, list] = {}
    unknown = []
    for f in sorted(path.rglob("*.txt")):
        key = f.relative_to(path).with_suffix("").as_posix()
        name = by_key.get(key)
        if name is None:
            unknown.append(key)
            continue
        rows[name] = []
        for i, line in enumerate(f.read_text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if line:
                rows[name].append(_parse_row(line.split(), f"{f}:{i}"))
    if unknown:
        raise ValueError(
            f"Detection files in {path} match no image of the image folder: {unknown[:10]}"
            + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else "")
        )
    return _pack(rows)


def read_detections(
    path: str | Path, fmt: str = "auto", image_names: Iterable[str] | None = None
) -> Detections:
    """Parse external detections in format 'coco', 'txt', 'dir' or 'auto' (by file type)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Detections file does not exist: {path}")
    if fmt == "auto":
        fmt = "dir" if path.is_dir() else ("coco" if path.suffix.lower() == ".json" else "txt")
    if fmt == "coco":
        return read_coco(path)
    if fmt == "txt":
        return read_txt(path)
    if fmt == "dir":
        if image_names is None:
            raise ValueError("The 'dir' detections format needs the image names")
        return read_txt_dir(path, image_names)
    raise ValueError(f"Unknown detections format '{fmt}'; expected auto, coco, txt or dir")
