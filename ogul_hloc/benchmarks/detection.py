"""Window-detection benchmark on any folder in LabelMeFacade layout.

ogul benchmark detection --images DIR/images --labels DIR/labels --out r.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import logger
from ..detection.detector import detect, get_detector
from ..detection.evaluate import evaluate_detections, split_labelme_day_night
from ..detection.labelme import read_label_boxes, read_rgb

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
AP_MIN_SCORE = 0.02  # detections down to this score are ranked for AP


def _pairs(images_dir: Path, labels_dir: Path, max_images: int | None) -> list[tuple[str, Path]]:
    """Sorted (image name, label path) pairs present in both folders."""
    images_dir, labels_dir = Path(images_dir), Path(labels_dir)
    for d in (images_dir, labels_dir):
        if not d.is_dir():
            raise FileNotFoundError(f"benchmark folder not found: {d}")
    out = []
    for p in sorted(images_dir.iterdir()):
        lab = labels_dir / f"{p.stem}.png"
        if p.suffix.lower() in IMAGE_EXTS and lab.is_file():
            out.append((p.name, lab))
    if not out:
        raise ValueError(f"no image/label pairs in {images_dir} and {labels_dir}")
    return out[:max_images] if max_images else out


def run_detection_benchmark(
    images_dir: Path,
    labels_dir: Path,
    out_json: Path | None,
    detectors: tuple[str, ...] = ("windownet", "mser"),
    max_images: int | None = None,
    scales: tuple[float, ...] = (1.0, 2.0),
) -> dict:
    """Evaluate detectors (AP50, recall50 at their operating threshold, per-image gt/tp/fp)."""
    pairs = _pairs(images_dir, labels_dir, max_images)
    gts = {name: read_label_boxes(lab) for name, lab in pairs}
    names = [n for n, _ in pairs]
    parts = split_labelme_day_night(names)
    result: dict = {"images_dir": str(images_dir), "n_images": len(names), "detectors": {}}
    for dname in detectors:
        det = get_detector(dname)
        thr = det.score_threshold
        preds, t_total = {}, 0.0
        for name in tqdm(names, desc=f"detect {dname}", leave=False):
            img = read_rgb(Path(images_dir) / name)
            t0 = time.perf_counter()
            preds[name] = detect(img, det, scales=scales, score_threshold=min(AP_MIN_SCORE, thr))
            t_total += time.perf_counter() - t0
        r = evaluate_detections(preds, gts, score_threshold=thr)
        entry = {
            "ap50": r["ap50"],
            "recall50": r["recall50"],
            "precision50": r["precision50"],
            "score_threshold": thr,
            "time_per_image_s": t_total / len(names),
            "per_image": r["per_image"],
        }
        for part, sub in parts.items():
            if sub:
                rp = evaluate_detections(
                    {k: preds[k] for k in sub}, {k: gts[k] for k in sub}, score_threshold=thr
                )
                entry[part] = {
                    "ap50": rp["ap50"], "recall50": rp["recall50"],
                    "precision50": rp["precision50"], "n_images": len(sub), "n_gt": rp["n_gt"],
                }  # fmt: skip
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
    """Print one line per detector and day/night subset."""
    print(f"{'detector':<11}{'subset':<7}{'images':>7}{'gt':>6}{'AP50':>8}{'R50':>8}"
          f"{'P50':>8}{'thr':>7}{'s/img':>8}")  # fmt: skip
    for dname, e in result["detectors"].items():
        for part in ("day", "night"):
            if part not in e:
                continue
            p = e[part]
            print(f"{dname:<11}{part:<7}{p['n_images']:>7}{p['n_gt']:>6}{_fmt(p['ap50']):>8}"
                  f"{_fmt(p['recall50']):>8}{_fmt(p['precision50']):>8}"
                  f"{e['score_threshold']:>7.3f}{e['time_per_image_s']:>8.3f}")  # fmt: skip


def cli(argv: list[str] | None = None) -> None:
    """CLI: evaluate window detectors on a LabelMeFacade-layout folder."""
    ap = argparse.ArgumentParser(
        prog="ogul benchmark detection",
        description=__doc__,
        formatter_class=argparse.RawTextHelpFormatter,
    )
    ap.add_argument("--images", type=Path, required=True, help="folder of NAME.jpg")
    ap.add_argument("--labels", type=Path, required=True, help="folder of NAME.png label maps")
    ap.add_argument("--out", type=Path, default=None, help="result JSON")
    ap.add_argument("--detectors", default="windownet,mser", help="comma-separated names")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--names", type=Path, default=None,
                    help="optional JSON split file; evaluates its 'val' names only")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    dets = tuple(d.strip() for d in args.detectors.split(",") if d.strip())
    if args.names is not None:
        # evaluate a subset (e.g. the validation split) through a temporary symlinked folder
        import tempfile

        names = json.loads(Path(args.names).read_text())["val"]
        with tempfile.TemporaryDirectory() as tmp:
            ti, tl = Path(tmp) / "images", Path(tmp) / "labels"
            ti.mkdir()
            tl.mkdir()
            for n in names:
                (ti / n).symlink_to((args.images / n).resolve())
                lab = args.labels / f"{Path(n).stem}.png"
                (tl / lab.name).symlink_to(lab.resolve())
            run_detection_benchmark(ti, tl, args.out, dets, args.max_images)
    else:
        run_detection_benchmark(args.images, args.labels, args.out, dets, args.max_images)
