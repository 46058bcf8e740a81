"""WxBS benchmark: fundamental-matrix recall of GT correspondences, methods side by side.

Protocol (WxBS paper, eq. 1): F from each method's matches with OpenCV USAC_MAGSAC (0.25 px,
confidence 0.999, 100000 iterations); per pair, the recall at θ is the fraction of hand-marked
correspondences whose symmetric epipolar distance under F is ≤ θ px (θ = 0…19); mean over pairs.
"""

from __future__ import annotations

import argparse
import json
import time
from copy import deepcopy
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import extract_features, logger, match_features
from ..pipeline import apply_weights_dir
from ..utils.base_model import merge_confs
from ..utils.io import read_objects
from ..utils.parsers import write_pairs
from . import wxbs_diagnose

THRESHOLDS = list(range(20))
NIGHT_PAIRS = {
    "WGLBS/berlin",
    "WGLBS/charlottenburg",
    "WGLBS/church",
    "WGLBS/him",
    "WGLBS/maidan",
    "WGLBS/ministry",
    "WGLBS/silasveta2",
    "WGLBS/warsaw",
}

_SIFT_OGUL = {"features": "sift", "matcher": "ogul", "objects": "windownet-aliked"}


def _boxes(*sources: str) -> dict[str, Any]:
    """sift+ogul with only the given box sources (its own object store, tagged)."""
    tag = "".join(sources)
    return {**_SIFT_OGUL, "objects_conf": {"geometry": {"sources": list(sources)}}, "tag": tag}


def _matcher(**conf: Any) -> dict[str, Any]:
    """sift+ogul with matcher-conf overrides (same object store)."""
    return {**_SIFT_OGUL, "matcher_conf": conf}


# method name -> feature/matcher/objects presets and their overrides
METHODS: dict[str, dict[str, Any]] = {
    "sift+nn-mutual": {"features": "sift", "matcher": "NN-mutual"},
    "sift+nn-ratio": {"features": "sift", "matcher": "NN-ratio"},
    "sift+adalam": {"features": "sift", "matcher": "adalam"},
    "sift+ogul": dict(_SIFT_OGUL),
    "aliked+nn-mutual": {"features": "aliked-n16", "matcher": "NN-mutual"},
    "aliked+ogul": {
        "features": "aliked-n16",
        "matcher": "ogul-aliked",
        "objects": "windownet-aliked",
    },
    # ablations (paper tables 2-4, and the additions beyond the paper)
    "sift+ogul-O": _boxes("O"),
    "sift+ogul-OA": _boxes("OA"),
    "sift+ogul-R": _boxes("R"),
    "sift+ogul-RA": _boxes("RA"),
    "sift+ogul-VP": _matcher(vp_constraint=True),
    "sift+ogul-noadd": _matcher(additional_matches=False),
    "sift+ogul-refine": _matcher(refine_guided=True),
    "sift+ogul-nocheck": _matcher(nn_check=False),
    # the paper's order: no appearance check, guided matches first, NN only on the rest
    "sift+ogul-paper": _matcher(nn_check=False, keep_confident_nn=False),
    "sift+ogul-avgpool": {**_SIFT_OGUL, "objects": "windownet-aliked-avg"},
    "sift+ogul-rawdesc": {**_SIFT_OGUL, "objects": "windownet-raw"},
    "sift+ogul-mser": {**_SIFT_OGUL, "objects": "mser-raw"},
}
DEFAULT_METHODS = (
    "sift+nn-mutual",
    "sift+nn-ratio",
    "sift+adalam",
    "sift+ogul",
    "aliked+nn-mutual",
    "aliked+ogul",
)


def find_pairs(root: Path) -> list[tuple[str, str, str, Path]]:
    """(pair id CATEGORY/SCENE, image0 name, image1 name, corrs path) under a WxBS root."""
    out = []
    for corrs in sorted(root.glob("*/*/corrs.txt")):
        scene = corrs.parent
        names = []
        for stem in ("01", "02"):
            cands = [scene / f"{stem}{ext}" for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG")]
            found = [c for c in cands if c.exists()]
            if not found:
                raise FileNotFoundError(f"WxBS pair {scene} has no {stem}.png/.jpg")
            names.append(found[0].relative_to(root).as_posix())
        out.append((scene.relative_to(root).as_posix(), names[0], names[1], corrs))
    if not out:
        raise FileNotFoundError(f"No CATEGORY/SCENE/corrs.txt found under {root}")
    return out


def load_corrs(path: Path) -> np.ndarray:
    """GT correspondences (N, 4): x1 y1 x2 y2, naming the file when malformed."""
    try:
        c = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise ValueError(f"Malformed correspondences file {path}: {e}") from e
    if c.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 columns (x1 y1 x2 y2), got {c.shape[1]}")
    return c


def symmetric_epipolar_distance(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Hartley-Zisserman symmetric epipolar distance (eq. 11.10), not squared, in px."""
    h0 = np.concatenate([p0, np.ones((len(p0), 1))], 1)
    h1 = np.concatenate([p1, np.ones((len(p1), 1))], 1)
    Fx0 = h0 @ F.T
    Ftx1 = h1 @ F
    num = np.sum(h1 * Fx0, 1) ** 2
    d = num * (
        1.0 / np.maximum(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2, 1e-12)
        + 1.0 / np.maximum(Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2, 1e-12)
    )
    return np.sqrt(d)


def estimate_f(p0: np.ndarray, p1: np.ndarray, seed: int = 0) -> np.ndarray | None:
    """F with OpenCV USAC_MAGSAC (0.25 px, 0.999, 100000 iterations); None when < 8 matches."""
    if len(p0) < 8:
        return None
    cv2.setRNGSeed(seed)
    F, mask = cv2.findFundamentalMat(
        p0.astype(np.float64), p1.astype(np.float64), cv2.USAC_MAGSAC, 0.25, 0.999, 100000
    )
    if F is None or F.shape != (3, 3):
        return None
    return F


def pair_recall(F: np.ndarray | None, corrs: np.ndarray, thresholds=THRESHOLDS) -> list[float]:
    """Recall of GT correspondences at each threshold (0 everywhere when F is None)."""
    if F is None:
        return [0.0] * len(thresholds)
    d = symmetric_epipolar_distance(F, corrs[:, :2], corrs[:, 2:])
    return [float(np.mean(d <= t)) for t in thresholds]


def _method_confs(method: str, weights_dir: Path | None):
    if method not in METHODS:
        raise KeyError(f"Unknown WxBS method '{method}'; choose from {sorted(METHODS)}")
    spec = METHODS[method]
    fconf = deepcopy(extract_features.confs[spec["features"]])
    mconf = merge_confs(
        match_features.confs[spec["matcher"]], {"model": spec.get("matcher_conf", {})}
    )
    oconf = None
    if spec.get("objects"):
        from .. import detect_objects

        oconf = merge_confs(detect_objects.confs[spec["objects"]], spec.get("objects_conf", {}))
        if spec.get("tag"):
            oconf["output"] = f"{oconf['output']}-{spec['tag']}"
    missing = apply_weights_dir(fconf, oconf, weights_dir)
    if missing:
        raise ValueError(
            f"Method {method} needs --weights-dir (a folder holding aliked/) for "
            + " and ".join(missing)
        )
    return fconf, mconf, oconf


def run(
    root: str | Path,
    out: str | Path,
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    weights_dir: str | Path | None = None,
    work_dir: str | Path | None = None,
    pairs_filter: list[str] | None = None,
    diagnose: bool = False,
) -> dict:
    """Run the benchmark; writes the JSON contract to out and prints night/day averages.

    With ``diagnose``, each OGuL pair also gets ``"homographies"`` (``wxbs_diagnose``).
    """
    root, out = Path(root), Path(out)
    work = Path(work_dir) if work_dir else out.parent / f"{out.stem}_work"
    work.mkdir(parents=True, exist_ok=True)
    weights_dir = Path(weights_dir) if weights_dir else None
    pairs = find_pairs(root)
    if pairs_filter:
        pairs = [p for p in pairs if p[0] in pairs_filter]
    images = sorted({n for _, a, b, _ in pairs for n in (a, b)})
    write_pairs(work / "pairs.txt", [(a, b) for _, a, b, _ in pairs])
    result: dict[str, Any] = {"thresholds": THRESHOLDS, "methods": {}}
    for method in methods:
        fconf, mconf, oconf = _method_confs(method, weights_dir)
        feats = extract_features.main(
            fconf, root, image_list=images, feature_path=work / f"{fconf['output']}.h5"
        )
        if oconf is not None:
            from .. import detect_objects

            objects = detect_objects.main(
                oconf, root, image_list=images, objects_path=work / f"{oconf['output']}.h5"
            )
            mconf["model"]["objects"] = str(objects)
            mconf["model"].setdefault("images", str(root))
        model = match_features.build_matcher(mconf)
        cache = match_features.FeatureCache()
        per_pair = {}
        for pid, a, b, corrs_path in pairs:
            f0, f1 = cache.get(feats, a), cache.get(feats, b)
            data = match_features.make_data(f0, f1, a, b)
            t = time.perf_counter()
            pred = model(data)
            dt = time.perf_counter() - t
            m0 = pred["matches0"][0].numpy()
            idx = np.where(m0 > -1)[0]
            p0, p1 = f0["keypoints"][idx], f1["keypoints"][m0[idx]]
            F = estimate_f(p0, p1)
            per_pair[pid] = {
                "recall": pair_recall(F, load_corrs(corrs_path)),
                "num_matches": int(len(idx)),
                "match_time_s": float(dt),
            }
            if diagnose and oconf is not None:
                per_pair[pid]["homographies"] = wxbs_diagnose.diagnose_pair(
                    pred.get("diagnostics") or {},
                    read_objects(objects, a)["boxes"],
                    load_corrs(corrs_path),
                    model.conf,
                )
        result["methods"][method] = {"pairs": per_pair}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(format_summary(result))
    if diagnose:
        print(wxbs_diagnose.summarize(result, NIGHT_PAIRS))
    return result


def averages(result: dict, at: int = 10) -> dict[str, dict[str, float]]:
    """Mean recall at one threshold over night-vs-day and day-vs-day pairs, per method."""
    ti = result["thresholds"].index(at)
    out = {}
    for method, r in result["methods"].items():
        night = [p["recall"][ti] for k, p in r["pairs"].items() if k in NIGHT_PAIRS]
        day = [p["recall"][ti] for k, p in r["pairs"].items() if k not in NIGHT_PAIRS]
        times = [p["match_time_s"] for p in r["pairs"].values()]
        out[method] = {
            "night": float(np.mean(night)) if night else float("nan"),
            "day": float(np.mean(day)) if day else float("nan"),
            "num_night": len(night),
            "num_day": len(day),
            "match_time_s": float(np.mean(times)) if times else float("nan"),
            "num_matches": float(np.mean([p["num_matches"] for p in r["pairs"].values()])),
        }
    return out


def format_summary(result: dict) -> str:
    """A table of mean recall at 5/10/15 px, night-vs-day and day-vs-day, per method."""
    lines = [
        f"{'method':<22} {'night@5':>8} {'night@10':>9} {'night@15':>9} "
        f"{'day@5':>7} {'day@10':>7} {'day@15':>7} {'matches':>8} {'time/pair':>10}"
    ]
    avg = {t: averages(result, t) for t in (5, 10, 15)}
    for m in result["methods"]:
        a5, a10, a15 = avg[5][m], avg[10][m], avg[15][m]
        lines.append(
            f"{m:<22} {a5['night']:8.3f} {a10['night']:9.3f} {a15['night']:9.3f} "
            f"{a5['day']:7.3f} {a10['day']:7.3f} {a15['day']:7.3f} {a10['num_matches']:8.0f} "
            f"{a10['match_time_s']:9.3f}s"
        )
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> dict:
    """ogul benchmark wxbs --root DIR --out FILE.json [--methods ...] [--weights-dir DIR]."""
    p = argparse.ArgumentParser(prog="ogul benchmark wxbs", description=__doc__)
    p.add_argument("--root", type=Path, required=True, help="folder of CATEGORY/SCENE pairs")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--weights-dir", type=Path, default=None)
    p.add_argument("--work-dir", type=Path, default=None, help="feature/object cache folder")
    p.add_argument("--pairs", default=None, help="comma-separated CATEGORY/SCENE subset")
    p.add_argument("--diagnose", action="store_true", help="GT check of every box homography")
    a = p.parse_args(argv)
    methods = [m for m in a.methods.split(",") if m]
    if a.weights_dir is None and any("aliked" in m or "ogul" in m for m in methods):
        from ..demo import find_shared_weights

        a.weights_dir = find_shared_weights()
        if a.weights_dir is not None:
            logger.info("Using weights from %s", a.weights_dir)
    return run(
        a.root,
        a.out,
        methods,
        a.weights_dir,
        a.work_dir,
        a.pairs.split(",") if a.pairs else None,
        a.diagnose,
    )


main = cli
