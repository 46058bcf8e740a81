"""Box-detection benchmark on a folder of images with LabelMe colour maps or YOLO labels.

ogul benchmark detection --images DIR/images --labels DIR/labels --out r.json
ogul benchmark detection --images spb/images --labels spb/labels --format yolo \
    --names ogul_hloc/detection/splits/scene_split.json --dataset spb --part val

Per class (window, door, sign, arch; those the labels and the detector know): AP50, AP75 and
recall50 at the detector's operating threshold, on real day images, on labelled night images
(LabelMeFacade ``barcelona_spain_night``) and on ``night_render``: every day image rendered at
night by the training's base night rendering (seeded per image). ``facade_precision50`` counts
only detections whose centre lies on a facade (LabelMeFacade building/window/door pixels, or
for YOLO labels the convex hull of all labelled boxes). The top-level ``ap50`` / ``recall50``
/ ``precision50`` / ``per_image`` are windows over the real images, as before.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import logger
from ..detection.datasets import FORMATS, facade_mask, label_file, read_labels
from ..detection.detector import detect, get_detector
from ..detection.evaluate import evaluate_detections, match_image, split_labelme_day_night
from ..detection.labelme import read_rgb
from ..utils.classes import BOX_CLASSES

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
AP_MIN_SCORE = 0.02  # detections down to this score are ranked for AP


def _pairs(
    images_dir: Path,
    labels_dir: Path,
    max_images: int | None,
    fmt: str = "labelme",
    stems: list[str] | None = None,
) -> list[tuple[str, Path]]:
    """Sorted (image name, label path) pairs present in both folders (only ``stems`` if given)."""
    images_dir, labels_dir = Path(images_dir), Path(labels_dir)
    if fmt not in FORMATS:
        raise ValueError(f"unknown label format {fmt!r}; known: {', '.join(FORMATS)}")
    for d in (images_dir, labels_dir):
        if not d.is_dir():
            raise FileNotFoundError(f"benchmark folder not found: {d}")
    # names may be stems ("a.21op7-p-139t000") or file names: strip image extensions only
    want = None if stems is None else {_stem(s) for s in stems}
    out = []
    for p in sorted(images_dir.iterdir()):
        lab = label_file(labels_dir, p.stem, fmt)
        if p.suffix.lower() in IMAGE_EXTS and lab.is_file() and (want is None or p.stem in want):
            out.append((p.name, lab))
    if not out:
        raise ValueError(f"no image/label pairs ({fmt}) in {images_dir} and {labels_dir}")
    return out[:max_images] if max_images else out


def _stem(name: str) -> str:
    """A name without its image extension (stems may contain dots)."""
    suffix = Path(name).suffix
    return name[: -len(suffix)] if suffix.lower() in IMAGE_EXTS else name


def render_night(img: np.ndarray, name: str) -> np.ndarray:
    """The benchmark's night version of a day image (base night rendering, seeded by name)."""
    from ..detection.train import night_augment

    rng = np.random.default_rng(zlib.crc32(name.encode()))
    out = night_augment(img.astype(np.float32) / 255.0, np.zeros((0, 4), np.float32), rng)
    return (out * 255 + 0.5).astype(np.uint8)


def _class_metrics(preds: dict, gts: dict, masks: dict, k: int, thr: float) -> dict:
    """AP50, AP75, recall50, precision50 and facade precision50 of class k over images."""
    p = {n: (v[0][v[2] == k], v[1][v[2] == k]) for n, v in preds.items()}
    g = {n: gts[n][0][gts[n][1] == k] for n in preds}
    r50 = evaluate_detections(p, g, score_threshold=thr, iou_thr=0.5)
    r75 = evaluate_detections(p, g, score_threshold=thr, iou_thr=0.75)
    n_in = n_tp_in = 0
    for n, (b, s) in p.items():  # detections at the threshold whose centre is on a facade
        keep = s >= thr
        b, s = b[keep], s[keep]
        if not len(b):
            continue
        tp = match_image(b, s, g[n], 0.5)
        m = masks[n]
        cx = np.clip(((b[:, 0] + b[:, 2]) / 2 + 0.5).astype(int), 0, m.shape[1] - 1)
        cy = np.clip(((b[:, 1] + b[:, 3]) / 2 + 0.5).astype(int), 0, m.shape[0] - 1)
        on = m[cy, cx]
        n_in += int(on.sum())
        n_tp_in += int((tp & on).sum())
    return {
        "ap50": r50["ap50"],
        "ap75": r75["ap50"],
        "recall50": r50["recall50"],
        "precision50": r50["precision50"],
        "facade_precision50": n_tp_in / n_in if n_in else float("nan"),
        "n_gt": r50["n_gt"],
        "n_det": r50["n_det"],
        "n_images": len(p),
    }


def run_detection_benchmark(
    images_dir: Path,
    labels_dir: Path,
    out_json: Path | None,
    detectors: tuple[str, ...] = ("windownet", "mser"),
    max_images: int | None = None,
    scales: tuple[float, ...] = (1.0, 2.0),
    fmt: str = "labelme",
    stems: list[str] | None = None,
    weights: Path | None = None,
    night_render: bool = True,
) -> dict:
    """Evaluate detectors per class on day, night and rendered-night images (see module doc)."""
    pairs = _pairs(images_dir, labels_dir, max_images, fmt, stems)
    names = [n for n, _ in pairs]
    images, gts, masks = {}, {}, {}
    for name, lab in pairs:
        img = read_rgb(Path(images_dir) / name)
        images[name] = img
        gts[name] = read_labels(lab, fmt, img.shape)
        masks[name] = facade_mask(lab, fmt, gts[name][0], img.shape)
    parts = split_labelme_day_night(names)
    if night_render and parts["day"]:
        parts["night_render"] = [f"{n}#night" for n in parts["day"]]
        for n in parts["day"]:
            gts[f"{n}#night"], masks[f"{n}#night"] = gts[n], masks[n]
    present = sorted({int(k) for _, cls in gts.values() for k in cls})
    result: dict = {
        "images_dir": str(images_dir),
        "format": fmt,
        "n_images": len(names),
        "detectors": {},
    }
    for dname in detectors:
        det = get_detector(dname, path=weights) if (dname == "windownet" and weights) else None
        det = det or get_detector(dname)
        classes = tuple(getattr(det, "classes", ("window",)))
        thr = det.score_threshold
        # each class is judged at its own operating threshold where the detector has one
        own = dict(zip(classes, getattr(det, "class_thresholds", None) or ()))
        class_thr = {k: own.get(BOX_CLASSES[k], thr) for k in range(len(BOX_CLASSES))}
        preds, t_total = {}, 0.0
        todo = names + (parts.get("night_render") or [])
        for key in tqdm(todo, desc=f"detect {dname}", leave=False):
            name = key.split("#")[0]
            img = images[name] if key == name else render_night(images[name], name)
            t0 = time.perf_counter()
            b, s, c = detect(img, det, scales, min(AP_MIN_SCORE, thr), return_classes=True)
            t_total += time.perf_counter() - t0 if key == name else 0.0
            # detector class index -> BOX_CLASSES index
            preds[key] = (b, s, np.array([BOX_CLASSES.index(classes[i]) for i in c], np.int64))
        real = {n: preds[n] for n in names}
        win = {n: (v[0][v[2] == 0], v[1][v[2] == 0]) for n, v in real.items()}
        r = evaluate_detections(win, {n: gts[n][0][gts[n][1] == 0] for n in names}, thr)
        entry = {
            "ap50": r["ap50"],
            "recall50": r["recall50"],
            "precision50": r["precision50"],
            "score_threshold": thr,
            "classes": list(classes),
            "time_per_image_s": t_total / len(names),
            "per_image": r["per_image"],
        }
        known = [k for k in present if BOX_CLASSES[k] in classes]
        for part, sub in parts.items():
            if not sub:
                continue
            sp = {k: preds[k] for k in sub}
            entry[part] = {
                BOX_CLASSES[k]: {
                    **_class_metrics(sp, gts, masks, k, class_thr[k]),
                    "score_threshold": class_thr[k],
                }
                for k in known
                if any((gts[n][1] == k).any() for n in sub)
            }
            if "window" in entry[part]:  # the former per-part keys (windows)
                w = entry[part]["window"]
                entry[part].update({q: w[q] for q in ("ap50", "recall50", "precision50")})
                entry[part]["n_images"], entry[part]["n_gt"] = len(sub), w["n_gt"]
        result["detectors"][dname] = entry
    _print_table(result)
    if out_json is not None:
        out_json = Path(out_json)
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=1))
        logger.info("detection benchmark -> %s", out_json)
    return result


def _fmt(x: float) -> str:
    return "  -  " if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.3f}"


def _print_table(result: dict) -> None:
    """Print one line per detector, subset and class."""
    print(f"{'detector':<11}{'subset':<13}{'class':<8}{'gt':>6}{'AP50':>7}{'AP75':>7}"
          f"{'R50':>7}{'P50':>7}{'fP50':>7}{'thr':>7}{'s/img':>7}")  # fmt: skip
    for dname, e in result["detectors"].items():
        for part in ("day", "night", "night_render"):
            for cname in BOX_CLASSES:
                p = e.get(part, {}).get(cname)
                if p is None:
                    continue
                print(f"{dname:<11}{part:<13}{cname:<8}{p['n_gt']:>6}{_fmt(p['ap50']):>7}"
                      f"{_fmt(p['ap75']):>7}{_fmt(p['recall50']):>7}{_fmt(p['precision50']):>7}"
                      f"{_fmt(p['facade_precision50']):>7}"
                      f"{p.get('score_threshold', e['score_threshold']):>7.3f}"
                      f"{e['time_per_image_s']:>7.3f}")  # fmt: skip


def _names_from(path: Path, dataset: str | None, part: str) -> list[str]:
    """Image names of a split JSON: ``{part: [...]}`` or, with dataset, ``{dataset: {part}}``."""
    d = json.loads(Path(path).read_text())
    if dataset is not None:
        if dataset not in d:
            raise ValueError(f"split file {path} has no dataset {dataset!r}")
        d = d[dataset]
    if part not in d:
        raise ValueError(f"split file {path} has no {part!r} list")
    return list(d[part])


def cli(argv: list[str] | None = None) -> None:
    """CLI: evaluate box detectors on a folder with LabelMe or YOLO labels."""
    ap = argparse.ArgumentParser(
        prog="ogul benchmark detection",
        description=__doc__,
        formatter_class=argparse.RawTextHelpFormatter,
    )
    ap.add_argument("--images", type=Path, required=True, help="folder of NAME.jpg")
    ap.add_argument("--labels", type=Path, required=True,
                    help="folder of NAME.png label maps (labelme) or NAME.txt (yolo)")  # fmt: skip
    ap.add_argument("--format", choices=FORMATS, default="labelme", help="label format")
    ap.add_argument("--out", type=Path, default=None, help="result JSON")
    ap.add_argument("--detectors", default="windownet,mser", help="comma-separated names")
    ap.add_argument("--weights", type=Path, default=None, help="windownet checkpoint to use")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--names", type=Path, default=None,
                    help="optional JSON split file; evaluates its --part names only")  # fmt: skip
    ap.add_argument("--dataset", default=None,
                    help="dataset key inside --names (labelmefacade, spb)")  # fmt: skip
    ap.add_argument("--part", default="val", help="list of --names to evaluate (default val)")
    ap.add_argument("--no-night-render", action="store_true", help="skip rendered night")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    dets = tuple(d.strip() for d in args.detectors.split(",") if d.strip())
    stems = None if args.names is None else _names_from(args.names, args.dataset, args.part)
    run_detection_benchmark(
        args.images, args.labels, args.out, dets, args.max_images, fmt=args.format,
        stems=stems, weights=args.weights, night_render=not args.no_night_render,
    )  # fmt: skip
