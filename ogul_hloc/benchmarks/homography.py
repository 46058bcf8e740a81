"""Homography set: hundreds of real day photos, each paired with a random warp of itself.

Pairs come from real day photos the window detector was not trained on: the test split of SPB
and of LabelMeFacade (``detection/splits/scene_split.json``), EVD (both sides of every pair)
and the MAGSAC facades. The LabelMeFacade images of ``detection/splits/labelmefacade_split.json``
"train", which the current ``weights/windownet.pt`` saw, are never used, whatever the scene
split says; without a scene split, SPB is used whole (no detector shipped so far saw it) and
LabelMeFacade not at all. LabelMeFacade's night photos (``barcelona_spain_night``) are left out.

Each pair is an image I (longest side ``MAX_SIDE``) and warp(I, H), with H a random realistic
homography: a viewpoint change (the camera orbits a point of the facade plane: yaw, pitch), a
scale in [0.5, 2], an in-plane rotation and a crop into a canvas of I's size; an H that keeps
too little of I in view is drawn again. With ``--night half|all``, the warped side (image 1,
the query) of a pair is relit to night by ``relight_night``, a rule unlike the detector's
training augmentation (``detection.train.night_augment``): a saturating tone curve with a
Purkinje shift instead of a gamma, lit regions found in the image's own dark blobs instead of
its GT boxes, bloom of the lit pixels and Lorentzian lamp halos instead of one Gaussian glow,
and raw-domain Poisson noise with column banding and JPEG compression. Everything is
deterministic from ``--seed``.

Per method (``methods.METHODS``, run through the WxBS benchmark's stage confs): the matches'
transfer errors under the true H (correct: < ``CORRECT_PX``), and the mean corner error of an H
that OpenCV's USAC (``cv2.UsacParams``, MAGSAC, a fixed ``randomGeneratorState``) fits to the
matches, whose recall at 3 / 5 / 10 px is reported; for OGuL methods also the census of right
box homographies (``wxbs_diagnose.hypothesis_census`` on a grid of exact correspondences) and
the repeatability of the boxes (``box_repeatability``), by day and by night.
The set's images, the feature and object stores and each method's per-pair rows (keyed by the
method's stage confs and the package's code) are cached under ``--out``: a rerun, or a run on
more pairs, only computes what is new.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from .. import logger
from ..geometry.quads import quad_iou
from ..methods import METHODS
from ..ogul.homography import project, transfer_errors
from ..utils.geometry import usac_params
from ..utils.io import read_image, read_objects
from . import wxbs, wxbs_diagnose

DEFAULT_ROOT = Path("/work/shared/data")
DEFAULT_METHODS = (
    "sift+nn-mutual",
    "sift+nn-ratio",
    "sift+ogul",
    "aliked+nn-mutual",
    "aliked+ogul",
)
# OGuL method -> the NN methods of the same features it is measured against
BASELINES = {
    "sift+ogul": ("sift+nn-mutual", "sift+nn-ratio"),
    "aliked+ogul": ("aliked+nn-mutual",),
}
SPLITS_DIR = Path(__file__).resolve().parents[1] / "detection" / "splits"
MAX_SIDE = 512
PAIRS_PER_SOURCE = 2  # pairs drawn from one source photo (sharing its image 0)
SET_VERSION = 3  # bump when the pairs' generation changes: the cached set is then rebuilt
THRESHOLDS = (3, 5, 10)  # homography recall thresholds (mean corner error, px)
CORRECT_PX = 3.0  # a match is correct when its transfer error under the true H is below this
GRID_STEP = 8  # px between the exact correspondences of the census
# the random homography: ranges of the drawn parameters
YAW_DEG = 50.0  # camera orbit about the facade's vertical axis, |yaw| <= this
PITCH_DEG = 25.0  # and about its horizontal axis
ROLL_DEG = 30.0  # in-plane rotation
SCALE_RANGE = (0.5, 2.0)
SHIFT = 0.25  # crop offset, fraction of the canvas
MIN_OVERLAP = 0.3  # of image 0 in view of image 1, and of image 1 showing image 0
# USAC homography estimation
USAC = {"threshold": 3.0, "confidence": 0.999, "max_iterations": 10000}


# ----------------------------------------------------------------------------- sources


def _split_names(name: str) -> dict | None:
    path = SPLITS_DIR / name
    return json.loads(path.read_text()) if path.exists() else None


def source_images(root: str | Path) -> list[str]:
    """Day photos unseen by the detector, as paths relative to ``root`` (module docstring)."""
    root = Path(root)
    scene = _split_names("scene_split.json")
    seen = _split_names("labelmefacade_split.json") or {}
    seen_lmf = {Path(n).stem for n in seen.get("train", [])}
    out: list[str] = []

    def add(folder: Path, stems: set[str] | None, exclude: set[str] = frozenset()) -> None:
        if not folder.is_dir():
            logger.warning("Homography set: %s is absent, skipped", folder)
            return
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() not in (".jpg", ".jpeg", ".png") or p.stem in exclude:
                continue
            if "night" in p.stem:  # day photos only (LabelMeFacade's barcelona_spain_night)
                continue
            if stems is None or p.stem in stems:
                out.append(p.relative_to(root).as_posix())

    add(root / "evd" / "1", None)
    add(root / "evd" / "2", None)
    magsac = root / "magsac-facades"
    if magsac.is_dir():
        out += [
            p.relative_to(root).as_posix()
            for p in sorted(magsac.iterdir())
            if p.suffix.lower() in (".jpg", ".png") and p.stem[-1:] in ("A", "B")
        ]
    if scene is None:
        logger.warning(
            "No %s: the homography set uses SPB whole and no LabelMeFacade image",
            SPLITS_DIR / "scene_split.json",
        )
        add(root / "spb-facades" / "images", None)
    else:
        add(root / "spb-facades" / "images", {Path(n).stem for n in scene["spb"]["test"]})
        lmf = {Path(n).stem for n in scene["labelmefacade"]["test"]}
        add(root / "labelmefacade" / "images", lmf, seen_lmf)
    if not out:
        raise FileNotFoundError(f"No source image for the homography set under {root}")
    return out


# ----------------------------------------------------------------------------- homographies


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def compose_homography(w: int, h: int, p: dict[str, float]) -> np.ndarray:
    """The H (image 0 -> canvas of the same size) of the parameters ``sample_homography`` draws.

    The camera (focal = the longest side) orbits the point of the facade plane seen at the image
    centre by yaw and pitch; the view is then scaled and rotated in plane about the centre and
    shifted by (dx, dy) canvas fractions.
    """
    f = float(max(w, h))
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    K = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    R = _rot(0, np.radians(p["pitch"])) @ _rot(1, np.radians(p["yaw"]))
    P = np.array([0.0, 0.0, 1.0])  # the orbited point on the plane z = 1
    t = -R @ (P - R.T @ P)  # camera 1 looks at P from the same distance
    H_view = K @ (R + np.outer(t, [0.0, 0.0, 1.0])) @ np.linalg.inv(K)
    # keep the centre where it was, then scale, roll and shift about it
    q = H_view @ np.array([c[0], c[1], 1.0])
    T_back = np.array([[1, 0, c[0] - q[0] / q[2]], [0, 1, c[1] - q[1] / q[2]], [0, 0, 1.0]])
    r = np.radians(p["roll"])
    s = p["scale"]
    A = np.array([[s * np.cos(r), -s * np.sin(r), 0], [s * np.sin(r), s * np.cos(r), 0], [0, 0, 1]])
    Tc = np.array([[1, 0, c[0]], [0, 1, c[1]], [0, 0, 1.0]])
    Ts = np.array([[1, 0, p["dx"] * w], [0, 1, p["dy"] * h], [0, 0, 1.0]])
    H = Ts @ Tc @ A @ np.linalg.inv(Tc) @ T_back @ H_view
    return H / H[2, 2]


def overlap(H: np.ndarray, w: int, h: int, n: int = 24) -> tuple[float, float]:
    """(fraction of image 0 in view of image 1, fraction of image 1 showing image 0) on an n×n
    grid; 0 when H sends part of image 0 behind the camera."""
    g = np.stack(np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n)), -1)
    g = g.reshape(-1, 2)

    def inside(q: np.ndarray) -> np.ndarray:
        return (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)

    q0, w0 = project(H, g)
    q1, w1 = project(np.linalg.inv(H), g)
    if (w0 <= 0).any():
        return 0.0, 0.0
    return float(np.mean(inside(q0))), float(np.mean(inside(q1) & (w1 > 0)))


def sample_homography(
    rng: np.random.Generator, w: int, h: int, tries: int = 200
) -> tuple[np.ndarray, dict[str, float]]:
    """A random realistic H for a w×h image and its parameters (module docstring ranges);
    drawn again until ``MIN_OVERLAP`` of both sides overlap."""
    for _ in range(tries):
        p = {
            "yaw": float(rng.uniform(-YAW_DEG, YAW_DEG)),
            "pitch": float(rng.uniform(-PITCH_DEG, PITCH_DEG)),
            "roll": float(rng.uniform(-ROLL_DEG, ROLL_DEG)),
            "scale": float(np.exp(rng.uniform(*np.log(SCALE_RANGE)))),
            "dx": float(rng.uniform(-SHIFT, SHIFT)),
            "dy": float(rng.uniform(-SHIFT, SHIFT)),
        }
        H = compose_homography(w, h, p)
        o0, o1 = overlap(H, w, h)
        if min(o0, o1) >= MIN_OVERLAP:
            return H, {**p, "overlap0": o0, "overlap1": o1}
    raise RuntimeError(f"No homography with {MIN_OVERLAP} overlap in {tries} draws ({w}x{h})")


def warp_image(image: np.ndarray, H: np.ndarray) -> np.ndarray:
    """warp(image, H) into a canvas of the image's size, low-pass filtered where H shrinks."""
    h, w = image.shape[:2]
    s = np.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2])))
    if s < 0.9:
        image = cv2.GaussianBlur(image, (0, 0), 0.5 * np.sqrt(1.0 / s**2 - 1.0))
    return cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)


# ----------------------------------------------------------------------------- night


def relight_night(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A uint8 RGB image relit to night (module docstring), deterministic per rng."""
    h, w = image.shape[:2]
    x = image.astype(np.float32) / 255.0
    lin = x**2.2
    # saturating tone curve (not a gamma) after an exposure drop, Purkinje shift to blue
    expo = float(np.exp(rng.uniform(np.log(0.02), np.log(0.12))))
    k = rng.uniform(0.3, 1.0)
    y = (1 + k) * (lin * expo) / (lin * expo + k)
    luma = y @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    desat = rng.uniform(0.4, 0.8)
    y = (1 - desat) * y + desat * luma[..., None] * np.array([0.75, 0.9, 1.15], np.float32)
    # a colour cast mixing the channels (sodium / mercury / LED street light)
    cast = [
        np.array([[1.0, 0.15, 0.0], [0.05, 0.75, 0.0], [0.0, 0.05, 0.4]]),
        np.array([[0.7, 0.1, 0.0], [0.1, 0.95, 0.1], [0.0, 0.15, 0.9]]),
        np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 1.0]]),
    ][int(rng.integers(3))]
    y = np.clip(y @ cast.T.astype(np.float32), 0, None) * rng.uniform(0.6, 1.0)
    # lit regions: a random subset of the image's own dark blobs (no labels used)
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    k = max(9, (min(h, w) // 12) | 1)
    dark = (cv2.blur(grey, (k, k)) - cv2.blur(grey, (5, 5))) > rng.uniform(8, 20)
    dark = cv2.morphologyEx(dark.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    bw, bh = stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]
    compact = (area >= 0.45 * bw * bh) & (np.maximum(bw, bh) <= 4 * np.minimum(bw, bh))
    ok = (area >= 40) & (area <= 0.02 * h * w) & compact
    ok[0] = False
    lit_ids = np.nonzero(ok & (rng.random(n) < rng.uniform(0.15, 0.5)))[0]
    light = np.zeros((h, w, 3), np.float32)
    if len(lit_ids):
        colours = np.stack(
            [
                np.ones(len(lit_ids)),
                rng.uniform(0.55, 0.95, len(lit_ids)),
                rng.uniform(0.2, 0.7, len(lit_ids)),
            ],
            1,
        ).astype(np.float32) * rng.uniform(0.2, 0.8, (len(lit_ids), 1)).astype(np.float32)
        table = np.zeros((n, 3), np.float32)
        table[lit_ids] = colours
        light = table[labels]
        # the day texture shows through the light (curtains, frames)
        light = light * (0.6 + 0.4 * x.mean(2, keepdims=True))
    y = np.maximum(y, light)
    # bloom of the lit pixels and a few lamp halos with a Lorentzian profile
    bright = np.clip(y - 0.6, 0, None)
    y = y + cv2.GaussianBlur(bright, (0, 0), rng.uniform(3, 8)) * rng.uniform(0.5, 1.5)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(int(rng.integers(0, 4))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, 0.8 * h)
        g = rng.uniform(0.01, 0.04) * max(h, w)
        halo = 1.0 / (1.0 + ((xx - cx) ** 2 + (yy - cy) ** 2) / (g * g))
        y = y + halo[..., None] * rng.uniform(0.3, 1.0) * np.array([1.0, 0.8, 0.5], np.float32)
    # raw-domain Poisson-Gaussian noise, column banding, 8 bits, JPEG
    photons = rng.uniform(150, 600)
    y = rng.poisson(np.clip(y, 0, 1) * photons).astype(np.float32) / photons
    y = y + rng.normal(0, rng.uniform(0.004, 0.015), y.shape).astype(np.float32)
    y = y + rng.normal(0, rng.uniform(0.0, 0.004), (1, w, 1)).astype(np.float32)
    out = (np.clip(y, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
    quality = int(rng.integers(55, 90))
    ok_, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


# ----------------------------------------------------------------------------- the set


def load_source(path: Path) -> np.ndarray:
    """A source photo as RGB uint8, longest side at most ``MAX_SIDE``."""
    image = read_image(path)
    h, w = image.shape[:2]
    if max(h, w) > MAX_SIDE:
        s = MAX_SIDE / max(h, w)
        image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    return image


def make_pair(image: np.ndarray, seed: int, index: int, night: str) -> dict[str, Any]:
    """Pair ``index`` of a source image: images, true H (0 -> 1) and its parameters."""
    rng = np.random.default_rng([seed, index])
    h, w = image.shape[:2]
    H, params = sample_homography(rng, w, h)
    images = [image, warp_image(image, H)]
    side = None
    if night == "all" or (night == "half" and index % 2 == 1):
        side = 1  # the query side: image 0, the day reference, is shared by a photo's pairs
        images[side] = relight_night(images[side], rng)
    return {"images": images, "H": H, "params": params, "night_side": side}


def build_set(
    root: Path, out: Path, num_pairs: int, seed: int, night: str
) -> tuple[Path, list[dict]]:
    """Write the pairs' images under out (reused when already there); returns the image folder
    and one record per pair (id, names, source, H, parameters, night side).

    Pairs 2k and 2k+1 share their source photo (``PAIRS_PER_SOURCE``) and its image 0, so a
    photo's features and objects serve both (with ``--night half``, one by day, one by night).
    """
    sources = source_images(root)
    key = hashlib.sha1(
        json.dumps([sources, MAX_SIDE, PAIRS_PER_SOURCE, SET_VERSION]).encode()
    ).hexdigest()[:8]
    image_dir = out / f"set-s{seed}-{night}-{key}"
    image_dir.mkdir(parents=True, exist_ok=True)
    order = np.random.default_rng(seed).permutation(len(sources))
    records = []
    for i in tqdm(range(num_pairs), desc="homography set", unit="pair"):
        k = order[(i // PAIRS_PER_SOURCE) % len(sources)]
        src = sources[k]
        pid = f"p{i:04d}"
        names = [f"src{k:04d}.png", f"{pid}_1.png"]
        meta = image_dir / f"{pid}.json"
        rec = json.loads(meta.read_text()) if meta.exists() else None
        if rec is None or not all((image_dir / n).exists() for n in rec["names"]):
            pair = make_pair(load_source(root / src), seed, i, night)
            for n, im in zip(names, pair["images"]):
                if not (n.startswith("src") and (image_dir / n).exists()):
                    cv2.imwrite(str(image_dir / n), im[..., ::-1])
            h, w = pair["images"][0].shape[:2]
            rec = {
                "id": pid,
                "names": names,
                "source": src,
                "size": [w, h],
                "H": pair["H"].tolist(),
                "params": pair["params"],
                "night_side": pair["night_side"],
            }
            meta.write_text(json.dumps(rec))
        records.append(rec)
    return image_dir, records


# ----------------------------------------------------------------------------- metrics


def estimate_homography(p0: np.ndarray, p1: np.ndarray, state: int = 0) -> np.ndarray | None:
    """H (p0 -> p1) by OpenCV USAC (MAGSAC score, sigma LO, ``USAC``) at a fixed random state;
    None with < 4 matches or when OpenCV fails on them."""
    if len(p0) < 4:
        return None
    params = usac_params(
        state,
        threshold=USAC["threshold"],
        confidence=USAC["confidence"],
        maxIterations=USAC["max_iterations"],
        loIterations=10,
        loSampleSize=50,
        sampler=cv2.SAMPLING_UNIFORM,
        isParallel=False,
    )
    try:
        H, _ = cv2.findHomography(
            np.ascontiguousarray(p0, np.float64), np.ascontiguousarray(p1, np.float64), params
        )
    except cv2.error as e:
        logger.debug("homography estimation failed on %d matches: %s", len(p0), e)
        return None
    if H is None or H.shape != (3, 3) or not np.isfinite(H).all():
        return None
    return H


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, w: int, h: int) -> float:
    """Mean distance of image 0's four corners mapped by the estimated and the true H (inf
    without an estimate or when a corner goes to infinity)."""
    if H_est is None:
        return float("inf")
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    q, wq = project(H_est, c)
    t, _ = project(np.asarray(H_true, np.float64), c)
    if (wq <= 0).any():
        return float("inf")
    e = float(np.mean(np.linalg.norm(q - t, axis=1)))
    return e if np.isfinite(e) else float("inf")


def match_metrics(
    p0: np.ndarray, p1: np.ndarray, H_true: np.ndarray, w: int, h: int, state: int = 0
) -> dict[str, Any]:
    """Matches, correct matches (< ``CORRECT_PX`` under the true H), corner error and recall at
    ``THRESHOLDS`` of one pair's matches."""
    e = transfer_errors(H_true, p0, p1, front_only=True)
    correct = int((e < CORRECT_PX).sum())
    err = corner_error(estimate_homography(p0, p1, state), H_true, w, h)
    return {
        "num_matches": int(len(p0)),
        "num_correct": correct,
        "frac_correct": correct / len(p0) if len(p0) else 0.0,
        "corner_error": err if np.isfinite(err) else None,
        "recall": {str(t): float(err <= t) for t in THRESHOLDS},
    }


def exact_correspondences(H: np.ndarray, w: int, h: int, step: int = GRID_STEP) -> np.ndarray:
    """(N, 4) x0 y0 x1 y1 on a grid of image 0 whose image under H lies in image 1."""
    g = np.stack(np.meshgrid(np.arange(0, w, step), np.arange(0, h, step)), -1).reshape(-1, 2)
    g = g.astype(np.float64)
    q, wq = project(np.asarray(H, np.float64), g)
    ok = (wq > 0) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
    return np.concatenate([g[ok], q[ok]], 1)


# ----------------------------------------------------------------------------- run


def _code_hash() -> str:
    """A hash of the package's Python sources: cached per-pair rows die with any code change."""
    h = hashlib.sha1()
    for f in sorted(Path(__file__).resolve().parents[1].rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()


# the matcher conf keys that the census reads (``wxbs_diagnose.hypothesis_census``)
CENSUS_KEYS = (
    "K",
    "iou_threshold",
    "lo_candidates",
    "lo_iterations",
    "max_condition",
    "max_homographies",
    "max_projections",
    "max_scale",
    "min_support",
    "r_search",
    "support_margin",
    "support_margin_px",
    "vp_constraint",
    "vp_max_angle",
    "vp_weight",
)


def box_repeatability(
    quads0: np.ndarray, quads1: np.ndarray, H: np.ndarray, w: int, h: int, iou: float = 0.5
) -> tuple[int, int]:
    """(inside, repeated): image 0's boxes whose true projection by H lies inside image 1
    (w x h), and how many of those overlap a box of image 1 with quad IoU > ``iou``."""
    q0 = np.asarray(quads0, np.float64).reshape(-1, 4, 2)
    if not len(q0):
        return 0, 0
    p, z = project(np.asarray(H, np.float64), q0)
    inside = (z > 0).all(1) & (p >= -0.5).all((1, 2)) & (p[..., 0] < w - 0.5).all(1)
    inside &= (p[..., 1] < h - 0.5).all(1)
    q1 = np.asarray(quads1, np.float64).reshape(-1, 4, 2)
    if not inside.any() or not len(q1):
        return int(inside.sum()), 0
    best = quad_iou(p[inside], q1, min_iou=iou, any_order=True).max(1)
    return int(inside.sum()), int((best > iou).sum())


def run_method(
    method: str,
    image_dir: Path,
    work: Path,
    records: list[dict],
    weights_dir: Path | None,
    census_cache: dict | None = None,
    detector_weights: Path | None = None,
) -> dict[str, dict]:
    """Per-pair metrics of one method ({pair id: {...}}), with the census for OGuL methods
    (shared through ``census_cache`` by methods of one object store and census conf);
    ``detector_weights``: the WindowNet checkpoint of the object stage (None: the shipped one)."""
    census_cache = {} if census_cache is None else census_cache
    images = sorted({n for r in records for n in r["names"]})
    prepared = wxbs.prepare_method(method, image_dir, work, images, weights_dir, detector_weights)
    confs, feats, objects, model, cache = prepared
    oconf = confs["objects"]
    key = hashlib.sha1(json.dumps([confs, USAC, CORRECT_PX], default=str).encode())
    key.update(_code_hash().encode())
    key = key.hexdigest()
    rows_path = work / f"rows-{method.replace('+', '_')}-{key[:8]}.json"
    done = json.loads(rows_path.read_text()) if rows_path.exists() else {}
    out = {}
    for j, r in enumerate(tqdm(records, desc=method, unit="pair")):
        if r["id"] in done:
            out[r["id"]] = done[r["id"]]
            continue
        a, b = r["names"]
        w, h = r["size"]
        H = np.asarray(r["H"], np.float64)
        p0, p1, dt, _, data = wxbs.match_pair(model, cache, feats, a, b)
        row = {**match_metrics(p0, p1, H, w, h), "match_time_s": float(dt)}
        if oconf is not None:
            ckey = (str(objects), r["id"], json.dumps([model.conf.get(k) for k in CENSUS_KEYS]))
            if ckey not in census_cache:
                obj0, obj1 = read_objects(objects, a), read_objects(objects, b)
                census = wxbs_diagnose.hypothesis_census(
                    obj0, obj1, exact_correspondences(H, w, h), model.conf
                )
                census["repeat"] = box_repeatability(obj0["boxes"], obj1["boxes"], H, w, h)
                census_cache[ckey] = census
            row["census"] = census_cache[ckey]
        out[r["id"]] = row
        if j % 50 == 49 or j == len(records) - 1:
            rows_path.write_text(json.dumps({**done, **out}))
    return out


def run(
    root: str | Path = DEFAULT_ROOT,
    out: str | Path = "outputs/homography",
    num_pairs: int = 500,
    night: str = "half",
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    weights_dir: str | Path | None = None,
    seed: int = 0,
    detector_weights: str | Path | None = None,
) -> dict:
    """Build the set under out, run every method, write out/results.json, print the tables
    (``detector_weights``: the OGuL methods' WindowNet checkpoint, None: the shipped one)."""
    root, out = Path(root), Path(out)
    weights_dir = Path(weights_dir) if weights_dir else None
    detector_weights = Path(detector_weights) if detector_weights else None
    image_dir, records = build_set(root, out, num_pairs, seed, night)
    work = image_dir.with_name(image_dir.name + "-work")
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "conf": {
            "root": str(root),
            "num_pairs": num_pairs,
            "night": night,
            "seed": seed,
            "max_side": MAX_SIDE,
            "thresholds": list(THRESHOLDS),
            "correct_px": CORRECT_PX,
            "usac": USAC,
            "detector_weights": None if detector_weights is None else str(detector_weights),
        },
        "pairs": records,
        "methods": {},
    }
    census_cache: dict = {}
    for method in methods:
        t = time.perf_counter()
        result["methods"][method] = {
            "pairs": run_method(
                method, image_dir, work, records, weights_dir, census_cache, detector_weights
            )
        }
        result["methods"][method]["wall_s"] = time.perf_counter() - t
        path = out / "results.json"  # written after each method: a late failure keeps the rest
        path.write_text(json.dumps(result, indent=1))
    print(format_summary(result))
    print(format_repeatability(result))
    print(format_targets(result))
    logger.info("Wrote %s", path)
    return result


# ----------------------------------------------------------------------------- tables


def _mean(x: Iterable[float]) -> float:
    x = list(x)
    return float(np.mean(x)) if x else float("nan")


def _fmt(x: float, spec: str = ".3f") -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, spec)


def summary(result: dict, ids: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Mean recall at each threshold, matches, correct matches and their fraction per method."""
    out = {}
    for m, r in result["methods"].items():
        rows = [r["pairs"][i] for i in (ids if ids is not None else r["pairs"])]
        s = {f"R@{t}": _mean(p["recall"][str(t)] for p in rows) for t in THRESHOLDS}
        s["matches"] = _mean(p["num_matches"] for p in rows)
        s["correct"] = _mean(p["num_correct"] for p in rows)
        s["frac_correct"] = _mean(p["frac_correct"] for p in rows)
        s["time"] = _mean(p["match_time_s"] for p in rows)
        s["pairs"] = len(rows)
        out[m] = s
    return out


def format_summary(result: dict) -> str:
    """Per method and per split (all, day, night): recall at 3/5/10 px and the matches."""
    splits = {"all": [r["id"] for r in result["pairs"]]}
    splits["day"] = [r["id"] for r in result["pairs"] if r["night_side"] is None]
    splits["night"] = [r["id"] for r in result["pairs"] if r["night_side"] is not None]
    lines = [
        f"{'split':<6} {'method':<18} {'pairs':>5} {'R@3':>6} {'R@5':>6} {'R@10':>6} "
        f"{'matches':>8} {'<3px':>7} {'frac':>6} {'time/pair':>9}"
    ]
    for split, ids in splits.items():
        if not ids and split != "all":
            continue
        for m, s in summary(result, ids).items():
            lines.append(
                f"{split:<6} {m:<18} {s['pairs']:5d} {_fmt(s['R@3']):>6} {_fmt(s['R@5']):>6} "
                f"{_fmt(s['R@10']):>6} {_fmt(s['matches'], '.0f'):>8} "
                f"{_fmt(s['correct'], '.0f'):>7} {_fmt(s['frac_correct']):>6} "
                f"{_fmt(s['time'], '.3f'):>8}s"
            )
    return "\n".join(lines)


def format_repeatability(result: dict) -> str:
    """Per OGuL method and split (day, night): the share of image 0's boxes inside image 1 that
    come back at their true place (IoU > 0.5), pooled over pairs, and its median per pair."""
    lines = [f"{'boxes repeated':<18} {'split':<6} {'pairs':>5} {'pooled':>7} {'median':>7}"]
    for m, r in result["methods"].items():
        for split in ("day", "night"):
            rep = [
                r["pairs"][p["id"]]["census"]["repeat"]
                for p in result["pairs"]
                if (p["night_side"] is None) == (split == "day")
                and "repeat" in r["pairs"].get(p["id"], {}).get("census", {})
            ]
            rep = np.array([x for x in rep if x[0] > 0], np.float64).reshape(-1, 2)
            if not len(rep):
                continue
            pooled, median = rep[:, 1].sum() / rep[:, 0].sum(), np.median(rep[:, 1] / rep[:, 0])
            lines.append(f"{m:<18} {split:<6} {len(rep):5d} {pooled:7.3f} {median:7.3f}")
    return "\n".join(lines)


def has_right_homography(row: dict) -> bool:
    """The census of a pair has a right box-pair homography with support (min_support)."""
    return bool(row.get("census", {}).get("correct", 0))


def targets(result: dict) -> dict[str, dict[str, dict[str, Any]]]:
    """Issue 24's target quantities per OGuL method, split by the census (right / no right).

    The better NN of a split is the baseline with the higher mean R@5 there. Per split: both
    R@5 means, the fraction of pairs where OGuL keeps >= 90 % of the better NN's correct
    matches, and the pairs OGuL wins / loses at 5 px against it.
    """
    res = result["methods"]
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for ogul, bases in BASELINES.items():
        bases = [b for b in bases if b in res]
        if ogul not in res or not bases:
            continue
        rows = res[ogul]["pairs"]
        out[ogul] = {}
        for split, want in (("right", True), ("no right", False)):
            ids = [i for i, r in rows.items() if has_right_homography(r) == want]
            entry: dict[str, Any] = {"pairs": len(ids)}
            if ids:
                means = {b: _mean(res[b]["pairs"][i]["recall"]["5"] for i in ids) for b in bases}
                best = max(bases, key=lambda b: (means[b], -bases.index(b)))
                nn = [res[best]["pairs"][i] for i in ids]
                og = [rows[i] for i in ids]
                keep = [o["num_correct"] >= 0.9 * n["num_correct"] for o, n in zip(og, nn)]
                r_o = np.array([o["recall"]["5"] for o in og])
                r_n = np.array([n["recall"]["5"] for n in nn])
                entry.update(
                    {
                        "better_nn": best,
                        "nn_R@5": means[best],
                        "ogul_R@5": float(r_o.mean()),
                        "keep90": float(np.mean(keep)),
                        "wins": int((r_o > r_n).sum()),
                        "losses": int((r_o < r_n).sum()),
                        "nn_correct": _mean(n["num_correct"] for n in nn),
                        "ogul_correct": _mean(o["num_correct"] for o in og),
                    }
                )
            out[ogul][split] = entry
    return out


def format_targets(result: dict) -> str:
    """The target table: per OGuL method and census split (see ``targets``)."""
    lines = [
        f"{'method':<12} {'census':<9} {'pairs':>5} {'better NN':<17} {'NN R@5':>7} "
        f"{'OGuL R@5':>8} {'keep>=90%':>9} {'wins':>5} {'losses':>6} {'NN <3px':>8} "
        f"{'OGuL <3px':>9}"
    ]
    for m, splits in targets(result).items():
        for split, e in splits.items():
            if not e["pairs"]:
                lines.append(f"{m:<12} {split:<9} {0:5d} {'–':<17}")
                continue
            lines.append(
                f"{m:<12} {split:<9} {e['pairs']:5d} {e['better_nn']:<17} "
                f"{_fmt(e['nn_R@5']):>7} {_fmt(e['ogul_R@5']):>8} {_fmt(e['keep90']):>9} "
                f"{e['wins']:5d} {e['losses']:6d} {_fmt(e['nn_correct'], '.0f'):>8} "
                f"{_fmt(e['ogul_correct'], '.0f'):>9}"
            )
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> dict:
    """ogul benchmark homography --out DIR [--pairs N] [--night none|half|all] [--methods ...]."""
    p = argparse.ArgumentParser(prog="ogul benchmark homography", description=__doc__)
    p.add_argument("--out", type=Path, required=True, help="folder of the set, caches and JSON")
    p.add_argument("--pairs", type=int, default=500)
    p.add_argument("--night", default="half", choices=("none", "half", "all"))
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--weights-dir", type=Path, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="../shared/data")
    p.add_argument(
        "--detector-weights",
        type=Path,
        default=None,
        help="WindowNet checkpoint for the OGuL methods' object stage (default: the shipped one)",
    )
    a = p.parse_args(argv)
    methods = [m for m in a.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"unknown methods {unknown}; choose from {sorted(METHODS)}")
    if a.pairs < 1:
        p.error("--pairs must be >= 1")
    if not a.root.is_dir():
        raise FileNotFoundError(f"Homography set root {a.root} does not exist")
    if a.detector_weights is not None and not a.detector_weights.is_file():
        raise FileNotFoundError(f"--detector-weights {a.detector_weights}: no such file")
    return run(a.root, a.out, a.pairs, a.night, methods, a.weights_dir, a.seed, a.detector_weights)
