"""`ogul benchmark geometry`: vanishing points, plane columns, box adjustment, speed.

Synthetic: VP angular errors, VP detection rates, plane-segmentation column accuracy and
box-alignment IoU on the synthetic city and on corner renders (``ogul_hloc.synth``). Real
(``--data DIR`` holding magsac-facades/ and evd/, e.g. ../shared/data): rectification residual
angles of the VP inlier segments and one figure per image. Speed: lines + VPs + plane
segmentation per 1024-px image as a ratio to pycolmap SIFT extraction.

    ogul benchmark geometry --out outputs/bench_geometry [--data DIR] [--city DIR] [--quick]

Without --city a 24-image city (16 db, 4 day, 4 night queries, 800x600) is generated once into
OUT/city (about 2 min on 2 cores) and reused.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..geometry import (
    SceneGeometry,
    align_boxes,
    analyze_image,
    boxes_to_quads,
    detect_line_segments,
    estimate_vanishing_points,
    plot_geometry,
    quad_iou,
    quads_to_boxes,
    rectification_residuals,
    rectify_planes,
    segment_planes,
)
from ..synth import default_conf, generate_city, tiny_conf
from ..synth.corner import render_corner

DETECT_DEG = 5.0  # a GT VP is detected when an estimated VP of its kind is within this angle


def vp_angles(est: np.ndarray, gt: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(len(est), len(gt)) angles (deg) between the 3-D directions of homogeneous VPs."""
    if len(est) == 0 or len(gt) == 0:
        return np.full((len(est), len(gt)), np.inf)
    Ki = np.linalg.inv(K)
    a, b = est @ Ki.T, gt @ Ki.T
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.abs(a @ b.T), 0, 1)))


# ----------------------------------------------------------------------------- data sources
def city_items(city_dir: Path) -> list[dict]:
    """Per-image ground truth from a generated synthetic city."""
    scene = json.loads((city_dir / "scene.json").read_text())
    vps = json.loads((city_dir / "gt" / "vps.json").read_text())
    wins = json.loads((city_dir / "gt" / "windows.json").read_text())
    items = []
    for name, meta in scene["images"].items():
        fx, fy, cx, cy = meta["camera"]["params"]
        K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
        img = cv2.imread(str(city_dir / "images" / name))
        if img is None:
            raise FileNotFoundError(f"cannot read synthetic image {city_dir / 'images' / name}")
        gt = vps[name]
        pid = np.load(city_dir / "gt" / (name.replace("/", "-") + ".npz"))["plane_id"]
        group = np.full(int(max(pid.max(), 0)) + 2, -1, np.int64)
        for gi, ids in enumerate(gt["horizontal_plane_ids"]):
            group[np.asarray(ids, int)] = gi
        gmap = np.where(pid >= 0, group[np.maximum(pid, 0)], -1)
        ng = len(gt["horizontal"])
        col_votes = np.stack([(gmap == g).sum(0) for g in range(ng)]) if ng else np.zeros((0, 1))
        col_gt = (
            np.where(col_votes.sum(0) > 0, col_votes.argmax(0), -1)
            if ng
            else np.full(pid.shape[1], -1)
        )
        items.append(
            {
                "name": name,
                "kind": meta["kind"],
                "image": img,
                "K": K,
                "vertical": np.asarray(gt["vertical"]),
                "horizontal": np.asarray(gt["horizontal"]).reshape(-1, 3),
                "column_gt": col_gt,
                "windows": np.asarray(wins[name], np.float32).reshape(-1, 4, 2),
            }
        )
    return items


def render_items(n: int, seed: int = 0) -> list[dict]:
    """Corner renders (``synth.corner``) with random viewpoints."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        r = render_corner(
            yaw=rng.uniform(20, 70),
            pitch=rng.uniform(-15, 12),
            roll=rng.uniform(-3, 3),
            focal=rng.uniform(400, 800),
            distance=rng.uniform(11, 18),
            seed=i,
        )
        items.append(
            {
                "name": f"render/{i:03d}",
                "kind": "render",
                "image": r.image,
                "K": r.K,
                "vertical": r.vp_vertical,
                "horizontal": r.vp_horizontal,
                "column_gt": r.column_gt,
                "windows": r.windows,
            }
        )
    return items


# ----------------------------------------------------------------------------- evaluation
def _mean(x: list[float]) -> float | None:
    return float(np.mean(x)) if x else None


def _box_ious(
    win: np.ndarray, g: SceneGeometry, jitter: float, rng: np.random.Generator
) -> dict[str, list[float]]:
    """IoU with the GT windows of their enclosing boxes before / after VP alignment, and of
    jittered boxes, per window."""
    if len(win) == 0:
        return {}
    boxes = quads_to_boxes(win)
    jb = boxes + rng.normal(0, jitter, boxes.shape)
    jb[:, 2:] = np.maximum(jb[:, 2:], jb[:, :2] + 1)
    quads = {
        "before": boxes_to_quads(boxes),
        "after": align_boxes(boxes, g)[0],
        "mid": align_boxes(boxes, g, {"fit": "midpoint"})[0],
        "before_j": boxes_to_quads(jb),
        "after_j": align_boxes(jb, g)[0],
    }
    return {k: np.diag(quad_iou(q, win)).tolist() for k, q in quads.items()}


def eval_synthetic(
    items: list[dict], use_k: bool, jitter: float, seed: int = 0, conf: dict | None = None
) -> dict:
    """VP errors / detection, column accuracy and box IoU over a list of GT items."""
    rng = np.random.default_rng(seed)
    v_err, h_err, v_det, h_det, col_acc, h_det_major = [], [], [], [], [], []
    ious: dict[str, list[float]] = {
        k: [] for k in ("before", "after", "mid", "before_j", "after_j")
    }
    for it in tqdm(items, desc=f"synthetic ({'K' if use_k else 'no K'})"):
        K = it["K"]
        g = analyze_image(it["image"], K=K if use_k else None, conf=conf)
        est_v = g.vps.vps[g.vps.kinds == 0]
        hidx = g.vps.horizontal
        est_h = g.vps.vps[hidx]
        a = vp_angles(est_v, it["vertical"][None], K)
        e = float(a.min()) if a.size else np.inf
        v_det.append(e < DETECT_DEG)
        if e < DETECT_DEG:
            v_err.append(e)
        ah = vp_angles(est_h, it["horizontal"], K)  # (n_est, n_gt)
        gt_cols = it["column_gt"]
        for j in range(len(it["horizontal"])):
            e = float(ah[:, j].min()) if len(est_h) else np.inf
            h_det.append(e < DETECT_DEG)
            if np.mean(gt_cols == j) >= 0.1:  # a major facade: >= 10 % of the columns
                h_det_major.append(e < DETECT_DEG)
            if e < DETECT_DEG:
                h_err.append(e)
        if np.any(gt_cols >= 0):
            face = np.full(len(g.vps) + 1, -1)
            if len(est_h) and len(it["horizontal"]):
                best = ah.argmin(1)
                ok = ah.min(1) < DETECT_DEG
                face[hidx[ok]] = best[ok]
            pred = face[g.columns]
            col_acc.append(float(np.mean(pred[gt_cols >= 0] == gt_cols[gt_cols >= 0])))
        for key, v in _box_ious(it["windows"], g, jitter, rng).items():
            ious[key] += v

    def stats(x: list[float]) -> dict[str, float | None]:
        x = np.asarray(x, float)
        return {
            "n": int(len(x)),
            "median": float(np.median(x)) if len(x) else None,
            "p90": float(np.percentile(x, 90)) if len(x) else None,
        }

    return {
        "images": len(items),
        "vertical_error_deg": stats(v_err),
        "horizontal_error_deg": stats(h_err),
        "all_error_deg": stats(v_err + h_err),
        "vertical_detection_rate": float(np.mean(v_det)) if v_det else None,
        "horizontal_detection_rate": float(np.mean(h_det)) if h_det else None,
        "num_gt_horizontal": len(h_det),
        "horizontal_detection_rate_major": float(np.mean(h_det_major)) if h_det_major else None,
        "num_gt_horizontal_major": len(h_det_major),
        "column_accuracy_mean": float(np.mean(col_acc)) if col_acc else None,
        "column_accuracy_median": float(np.median(col_acc)) if col_acc else None,
        "box_iou_axis_aligned": _mean(ious["before"]),
        "box_iou_aligned_inscribed": _mean(ious["after"]),
        "box_iou_aligned_midpoint": _mean(ious["mid"]),
        f"box_iou_axis_aligned_jitter{jitter:g}px": _mean(ious["before_j"]),
        f"box_iou_aligned_jitter{jitter:g}px": _mean(ious["after_j"]),
        "num_windows": len(ious["before"]),
    }


def real_images(data: Path | None) -> list[Path]:
    """Facade images of DATA/magsac-facades and the facade pairs of DATA/evd (none without)."""
    if data is None:
        return []
    paths = sorted((data / "magsac-facades").glob("*[AB].*"))
    for n in ("cafe", "dum", "grand", "vin"):
        paths += [data / "evd" / s / f"{n}.png" for s in ("1", "2")]
    return [p for p in paths if p.exists()]


def eval_real(out: Path, data: Path, limit: int | None = None) -> dict:
    """Rectification residuals (deg) of VP inlier segments; one figure per image."""
    res = {}
    all_res = []
    for p in tqdm(real_images(data)[:limit], desc="real facades"):
        img = cv2.imread(str(p))
        if img is None:
            raise FileNotFoundError(f"cannot read {p}")
        name = p.relative_to(data).as_posix()
        g = analyze_image(img)
        planes = rectify_planes(img, g)
        r = [rectification_residuals(pl, g) for pl in planes]
        r = np.concatenate(r) if r else np.zeros(0)
        all_res.append(r)
        res[name] = {
            "vp_kinds": g.vps.kinds.tolist(),
            "planes": len(planes),
            "segments": int(len(r)),
            "median_deg": float(np.median(r)) if len(r) else None,
            "p90_deg": float(np.percentile(r, 90)) if len(r) else None,
            "frac_below_1deg": float(np.mean(r < 1.0)) if len(r) else None,
        }
        fig_name = Path(name).with_suffix("").as_posix().replace("/", "-") + ".png"
        plot_geometry(img, g, out / "figures" / fig_name, planes=planes)
    r = np.concatenate(all_res) if all_res else np.zeros(0)
    res["ALL"] = {
        "segments": int(len(r)),
        "median_deg": float(np.median(r)) if len(r) else None,
        "p90_deg": float(np.percentile(r, 90)) if len(r) else None,
        "frac_below_1deg": float(np.mean(r < 1.0)) if len(r) else None,
    }
    return res


def eval_speed(data: Path | None, repeats: int = 3) -> dict:
    """Lines + VPs + plane segmentation per 1024-px image vs pycolmap SIFT (same images)."""
    import pycolmap

    imgs = []
    for p in real_images(data)[:4]:
        im = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        s = 1024 / max(im.shape)
        imgs.append((p.name, cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)))
    if not imgs:
        r = render_corner(width=1024, height=768, focal=800)
        imgs.append(("render", r.image))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sift = pycolmap.Sift()
    out = {}
    for name, im in imgs:
        tg, ts = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            seg = detect_line_segments(im)
            t1 = time.perf_counter()
            vp = estimate_vanishing_points(seg, (im.shape[1], im.shape[0]))
            t2 = time.perf_counter()
            geom = SceneGeometry(seg, vp, (im.shape[1], im.shape[0]))
            segment_planes(geom, geom.image_size)
            t3 = time.perf_counter()
            tg.append((t1 - t0, t2 - t1, t3 - t2, t3 - t0))
            t0 = time.perf_counter()
            kp, _ = sift.extract(np.ascontiguousarray(im))
            ts.append(time.perf_counter() - t0)
        tg = np.median(np.asarray(tg), axis=0)
        out[name] = {
            "size": list(im.shape[::-1]),
            "lines_s": tg[0],
            "vps_s": tg[1],
            "planes_s": tg[2],
            "geometry_s": tg[3],
            "sift_s": float(np.median(ts)),
            "sift_keypoints": int(len(kp)),
            "ratio": float(tg[3] / np.median(ts)),
        }
    out["median_ratio"] = float(np.median([v["ratio"] for v in out.values()]))
    # quad IoU, 200 x 200 pairs, worst case: every pair's bounding boxes overlap
    rng = np.random.default_rng(0)
    ang = np.sort(rng.uniform(0, 2 * np.pi, (400, 4)), 1)
    q = (
        50
        + rng.uniform(0, 20, (400, 1, 2))
        + rng.uniform(30, 50, (400, 1, 1)) * np.stack([np.cos(ang), np.sin(ang)], -1)
    )
    t0 = time.perf_counter()
    quad_iou(q[:200], q[200:])
    out["quad_iou_200x200_s"] = time.perf_counter() - t0
    return out


def cli(argv: list[str] | None = None) -> None:
    """Run the geometry benchmark and write results.json (+ figures) under --out."""
    ap = argparse.ArgumentParser(prog="ogul benchmark geometry", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/bench_geometry"))
    ap.add_argument("--city", type=Path, default=None, help="an already generated city")
    ap.add_argument(
        "--data", type=Path, default=None, help="folder of magsac-facades/ and evd/ (real images)"
    )
    ap.add_argument("--num-renders", type=int, default=40)
    ap.add_argument("--jitter", type=float, default=1.5, help="box jitter (px std)")
    ap.add_argument(
        "--quick", action="store_true", help="tiny city, 10 renders, 2 real images, no speed"
    )
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    items: dict[str, list[dict]] = {}
    city = args.city
    if city is None:  # generated once under --out and reused by later runs
        city = args.out / ("city_tiny" if args.quick else "city")
        if not (city / "scene.json").exists():
            conf = dict(tiny_conf) if args.quick else dict(default_conf)
            if not args.quick:
                conf.update(num_db=16, num_queries_day=4, num_queries_night=4)
            generate_city(city, conf)
    for it in city_items(city):
        key = "city_night" if it["kind"] == "query_night" else "city_day"
        items.setdefault(key, []).append(it)
    items["renders"] = render_items(10 if args.quick else args.num_renders)
    for key, its in items.items():
        for use_k in (True, False):
            results[f"{key}/{'K' if use_k else 'noK'}"] = eval_synthetic(its, use_k, args.jitter)
    if args.data is not None:
        results["real"] = eval_real(args.out, args.data, limit=2 if args.quick else None)
    if not args.quick:
        results["speed"] = eval_speed(args.data)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(summary(results))
    print(f"full results: {args.out / 'results.json'}")


def summary(results: dict) -> str:
    """Compact text table of the benchmark results."""
    lines = []
    for key, r in results.items():
        if key in ("real", "speed"):
            continue
        v, h = r["vertical_error_deg"], r["horizontal_error_deg"]

        def f(x: float | None) -> str:
            return "  -  " if x is None else f"{x:5.2f}"

        lines.append(
            f"{key:16s} n={r['images']:3d} VPerr vert med/p90 {f(v['median'])}/{f(v['p90'])} "
            f"hor {f(h['median'])}/{f(h['p90'])} | det vert {f(r['vertical_detection_rate'])} "
            f"hor {f(r['horizontal_detection_rate'])} (of {r['num_gt_horizontal']}; "
            f"major {f(r['horizontal_detection_rate_major'])} of {r['num_gt_horizontal_major']}) | "
            f"col acc {f(r['column_accuracy_mean'])} | IoU box {f(r['box_iou_axis_aligned'])} -> "
            f"OA {f(r['box_iou_aligned_inscribed'])} (midpoint {f(r['box_iou_aligned_midpoint'])})"
        )
    for name, r in results.get("real", {}).items():
        med = "-" if r["median_deg"] is None else f"{r['median_deg']:.2f}"
        p90 = "-" if r["p90_deg"] is None else f"{r['p90_deg']:.2f}"
        lines.append(f"real {name:32s} segs {r['segments']:5d} residual med {med} p90 {p90}")
    for name, r in results.get("speed", {}).items():
        if isinstance(r, dict):
            lines.append(
                f"speed {name:20s} geometry {r['geometry_s']:.3f}s (lines {r['lines_s']:.3f}, "
                f"vps {r['vps_s']:.3f}, planes {r['planes_s']:.3f}) sift {r['sift_s']:.3f}s "
                f"ratio {r['ratio']:.2f}"
            )
    if "speed" in results:
        lines.append(f"speed median ratio geometry/sift: {results['speed']['median_ratio']:.2f}")
        lines.append(
            f"quad_iou 200x200 (all overlapping): {results['speed']['quad_iou_200x200_s']:.3f}s"
        )
    return "\n".join(lines)
