"""WxBS benchmark: fundamental-matrix recall of GT correspondences, methods side by side.

Protocol (WxBS paper, eq. 1): F from each method's matches with OpenCV's USAC (MAGSAC score,
sigma local optimisation, 0.25 px, confidence 0.999, 100000 iterations); per pair, the recall
at θ is the fraction of hand-marked correspondences whose symmetric epipolar distance under F
is ≤ θ px (θ = 0…19). RANSAC runs at several random states (``--ransac-states``): a pair's
recall is its mean over the states (its spread is reported beside it), a split's the mean of
its pairs' means.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import detect_objects, logger, match_features, pipeline
from ..methods import METHODS, method_conf
from ..orchestrate import Stages
from ..utils.geometry import fit_fundamental_usac, usac_params
from ..utils.io import read_objects
from ..utils.parsers import parse_image_list, write_pairs
from ..utils.weights import add_weights_option
from . import wxbs_diagnose

if TYPE_CHECKING:
    from ..utils.base_model import BaseModel

THRESHOLDS = list(range(20))
# the night-vs-day pairs of ../shared/data/wxbs (one CATEGORY/SCENE per line)
DEFAULT_NIGHT_PAIRS = Path(__file__).with_name("wxbs_night_pairs.txt")
OBJECTS = "windownet-aliked"  # object preset of the OGuL methods
DEFAULT_RANSAC_STATES = 5
DASH = "–"  # printed for a split with no pairs
DEFAULT_METHODS = (
    "sift+nn-mutual",
    "sift+nn-ratio",
    "sift+adalam",
    "sift+ogul",
    "aliked+nn-mutual",
    "aliked+ogul",
)


def night_pairs(path: str | Path | None = None) -> set[str]:
    """The CATEGORY/SCENE ids of the night-vs-day pairs listed in a file (default: the list
    for ../shared/data/wxbs shipped beside this module)."""
    return set(parse_image_list(DEFAULT_NIGHT_PAIRS if path is None else path))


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


def estimate_f(p0: np.ndarray, p1: np.ndarray, state: int = 0) -> np.ndarray | None:
    """F with OpenCV USAC (``usac_params(state)``); None when < 8 matches or when OpenCV
    fails on the matches (an F failure: recall 0)."""
    F, why = fit_fundamental_usac(p0, p1, usac_params(state))
    if F is None and len(p0) >= 8 and why != "no F":
        logger.warning("F estimation failed on %d matches (%s): recall 0", len(p0), why)
    return F


def state_recalls(
    p0: np.ndarray,
    p1: np.ndarray,
    corrs: np.ndarray,
    states: int,
    thresholds: list[int] = THRESHOLDS,
) -> np.ndarray:
    """(states, T) recall of the GT correspondences under F estimated at states 0…states-1."""
    return np.array(
        [pair_recall(estimate_f(p0, p1, s), corrs, thresholds) for s in range(states)], float
    ).reshape(states, len(thresholds))


def pair_recall(
    F: np.ndarray | None, corrs: np.ndarray, thresholds: list[int] = THRESHOLDS
) -> list[float]:
    """Recall of GT correspondences at each threshold (0 everywhere when F is None)."""
    if F is None:
        return [0.0] * len(thresholds)
    d = symmetric_epipolar_distance(F, corrs[:, :2], corrs[:, 2:])
    return [float(np.mean(d <= t)) for t in thresholds]


def method_stage_confs(
    method: str, weights_dir: Path | None, detector_weights: Path | None = None
) -> dict:
    """Features, matcher and objects stage confs of a method (``methods.METHODS``); with
    ``detector_weights``, the object stage's WindowNet loads that checkpoint."""
    conf = pipeline.resolve({**method_conf(method, OBJECTS), "weights_dir": weights_dir})
    out = {k: conf[k] for k in ("features", "matcher", "objects")}
    if detector_weights is not None and out["objects"] is not None:
        out["objects"] = detect_objects.with_detector_weights(out["objects"], detector_weights)
    return out


def match_pair(
    model: BaseModel, cache: match_features.FeatureCache, feats: Path, a: str, b: str
) -> tuple[np.ndarray, np.ndarray, float, dict, dict]:
    """Matched keypoints (M,2) of both images of a pair, the matcher's time (s), diagnostics
    and the matcher's input (the data dict)."""
    f0, f1 = cache.get(feats, a), cache.get(feats, b)
    data = match_features.make_data(f0, f1, a, b)
    t = time.perf_counter()
    pred = model(data)
    dt = time.perf_counter() - t
    m0 = pred["matches0"][0].cpu().numpy()
    idx = np.where(m0 > -1)[0]
    diagnostics = pred.get("diagnostics") or {}
    return f0["keypoints"][idx], f1["keypoints"][m0[idx]], dt, diagnostics, data


def prepare_method(
    method: str,
    root: Path,
    work: Path,
    images: list[str],
    weights_dir: Path | None,
    detector_weights: Path | None = None,
) -> tuple[dict, Path, Path | None, Any, Any]:
    """A method's stores for ``images`` under ``work`` (features, objects where it has them),
    its matcher and a feature cache: ``(confs, features, objects or None, matcher, cache)``."""
    confs = method_stage_confs(method, weights_dir, detector_weights)
    run = Stages(confs["features"], confs["matcher"], confs["objects"], root, work)
    run.prepare(images)
    return confs, run.features, run.objects, run.matcher(), match_features.FeatureCache()


def run_method(
    method: str,
    root: Path,
    work: Path,
    pairs: list,
    weights_dir: Path | None,
    diagnose: bool = False,
    ransac_states: int = DEFAULT_RANSAC_STATES,
    detector_weights: Path | None = None,
) -> dict:
    """Per-pair recall (mean and spread over the RANSAC states), match count and time of one
    method ({pair id: {...}}); with diagnose, an OGuL pair also gets ``"homographies"`` and
    ``"hypotheses"`` (``wxbs_diagnose``)."""
    images = sorted({n for _, a, b, _ in pairs for n in (a, b)})
    confs, feats, objects, model, cache = prepare_method(
        method, root, work, images, weights_dir, detector_weights
    )
    oconf = confs["objects"]
    per_pair = {}
    for pid, a, b, corrs_path in pairs:
        p0, p1, dt, diagnostics, data = match_pair(model, cache, feats, a, b)
        corrs = load_corrs(corrs_path)
        rec = state_recalls(p0, p1, corrs, ransac_states)
        if len(p0) >= 8 and not rec.any():
            logger.warning("%s, %s: recall 0 at every state from %d matches", method, pid, len(p0))
        per_pair[pid] = {
            "recall": rec.mean(0).tolist(),
            "recall_std": rec.std(0).tolist(),
            "recall_states": rec.tolist(),
            "num_matches": int(len(p0)),
            "match_time_s": float(dt),
        }
        if diagnose and oconf is not None:
            obj0, obj1 = read_objects(objects, a), read_objects(objects, b)
            per_pair[pid]["homographies"] = wxbs_diagnose.diagnose_pair(
                diagnostics, obj0["boxes"], corrs, model.conf
            )
            per_pair[pid]["hypotheses"] = wxbs_diagnose.hypothesis_census(
                obj0, obj1, corrs, model.conf, model.evidence_ranker(data)
            )
    return per_pair


def run(
    root: str | Path,
    out: str | Path,
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    weights_dir: str | Path | None = None,
    work_dir: str | Path | None = None,
    pairs_filter: list[str] | None = None,
    night_pairs_file: str | Path | None = None,
    diagnose: bool = False,
    ransac_states: int = DEFAULT_RANSAC_STATES,
    detector_weights: str | Path | None = None,
) -> dict:
    """Run the benchmark; writes the JSON contract to out and prints the per-pair table and
    the night/day averages (F at ``ransac_states`` random states per pair).

    With ``diagnose``, each OGuL pair also gets ``"homographies"`` (every candidate judged) and
    ``"hypotheses"`` (the census of all box-pair homographies, ``wxbs_diagnose``).
    ``detector_weights``: a WindowNet checkpoint the OGuL methods' object stage uses instead of
    the shipped one (recorded in the JSON).
    """
    root, out = Path(root), Path(out)
    detector_weights = Path(detector_weights) if detector_weights else None
    if detector_weights is not None and not detector_weights.is_file():
        raise FileNotFoundError(f"--detector-weights {detector_weights}: no such file")
    work = Path(work_dir) if work_dir else out.parent / f"{out.stem}_work"
    work.mkdir(parents=True, exist_ok=True)
    weights_dir = Path(weights_dir) if weights_dir else None
    pairs = find_pairs(root)
    if pairs_filter:
        pairs = [p for p in pairs if p[0] in pairs_filter]
    write_pairs(work / "pairs.txt", [(a, b) for _, a, b, _ in pairs])
    night = night_pairs(night_pairs_file)
    if ransac_states < 1:
        raise ValueError(f"--ransac-states must be at least 1, got {ransac_states}")
    result: dict[str, Any] = {"thresholds": THRESHOLDS, "ransac_states": ransac_states}
    result["methods"] = {}
    if detector_weights is not None:
        result["detector_weights"] = str(detector_weights)
    result["night_pairs"] = sorted(night & {p[0] for p in pairs})
    if not result["night_pairs"]:
        logger.warning(
            "No pair of %s is listed as night-vs-day in %s: every pair counts as day "
            "(give --night-pairs FILE)",
            root,
            night_pairs_file or DEFAULT_NIGHT_PAIRS,
        )
    for method in methods:  # every method's weights before the first one runs
        pipeline.check_weights(method_stage_confs(method, weights_dir, detector_weights))
    out.parent.mkdir(parents=True, exist_ok=True)
    for method in methods:
        per_pair = run_method(
            method, root, work, pairs, weights_dir, diagnose, ransac_states, detector_weights
        )
        result["methods"][method] = {"pairs": per_pair}
        out.write_text(json.dumps(result, indent=2))  # the finished methods, if a later one fails
    print(format_pairs(result))
    print(format_summary(result))
    if diagnose:
        print(wxbs_diagnose.summarize(result, night))
    return result


def averages(result: dict, at: int = 10) -> dict[str, dict[str, float]]:
    """Mean recall at one threshold over night-vs-day and day-vs-day pairs, per method."""
    ti = result["thresholds"].index(at)
    nights = set(result.get("night_pairs", ()))
    out = {}
    for method, r in result["methods"].items():
        night = [p["recall"][ti] for k, p in r["pairs"].items() if k in nights]
        day = [p["recall"][ti] for k, p in r["pairs"].items() if k not in nights]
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


def _cell(x: float, width: int) -> str:
    """A recall cell: three decimals, or "–" for a split with no pairs."""
    return f"{DASH:>{width}}" if not np.isfinite(x) else f"{x:{width}.3f}"


def format_summary(result: dict) -> str:
    """A table of mean recall at 5/10/15 px, night-vs-day and day-vs-day, per method (the
    mean over a split's pairs of each pair's mean over the RANSAC states; "–": no pair)."""
    lines = [
        f"{'method':<22} {'night@5':>8} {'night@10':>9} {'night@15':>9} "
        f"{'day@5':>7} {'day@10':>7} {'day@15':>7} {'matches':>8} {'time/pair':>10}"
    ]
    avg = {t: averages(result, t) for t in (5, 10, 15)}
    for m in result["methods"]:
        a5, a10, a15 = avg[5][m], avg[10][m], avg[15][m]
        cells = [_cell(a5["night"], 8), _cell(a10["night"], 9), _cell(a15["night"], 9)]
        cells += [_cell(a["day"], 7) for a in (a5, a10, a15)]
        lines.append(
            f"{m:<22} {' '.join(cells)} {a10['num_matches']:8.0f} {a10['match_time_s']:9.3f}s"
        )
    return "\n".join(lines)


def format_pairs(result: dict, at: int = 10) -> str:
    """Per-pair recall at ``at`` px, mean ± spread (std) over the RANSAC states, per method."""
    ti = result["thresholds"].index(at)
    nights = set(result.get("night_pairs", ()))
    methods = list(result["methods"])
    states = result.get("ransac_states", 1)
    head = f"recall@{at}, mean ± std over {states} RANSAC states"
    lines = [f"{head:<34} " + " ".join(f"{m:>16}" for m in methods)]
    pids = sorted({k for r in result["methods"].values() for k in r["pairs"]})
    for pid in pids:
        cells = []
        for m in methods:
            p = result["methods"][m]["pairs"].get(pid)
            if p is None:
                cells.append(f"{DASH:>16}")
                continue
            sd = p.get("recall_std", [0.0] * len(p["recall"]))[ti]
            cells.append(f"{p['recall'][ti]:>9.3f} ± {sd:.3f}")
        split = "night" if pid in nights else "day"
        lines.append(f"{pid:<28} {split:<5} " + " ".join(cells))
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> dict:
    """ogul benchmark wxbs --root DIR --out FILE.json [--methods ...] [--weights-dir DIR]."""
    p = argparse.ArgumentParser(prog="ogul benchmark wxbs", description=__doc__)
    p.add_argument("--root", type=Path, required=True, help="folder of CATEGORY/SCENE pairs")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    add_weights_option(p)
    p.add_argument("--work-dir", type=Path, default=None, help="feature/object cache folder")
    p.add_argument("--pairs", default=None, help="comma-separated CATEGORY/SCENE subset")
    p.add_argument(
        "--night-pairs",
        type=Path,
        default=None,
        help="file of night-vs-day CATEGORY/SCENE ids, one per line (default: ../shared's list)",
    )
    p.add_argument(
        "--diagnose",
        action="store_true",
        help="GT check of every box homography, and a census of all box-pair homographies",
    )
    p.add_argument(
        "--ransac-states",
        type=int,
        default=DEFAULT_RANSAC_STATES,
        help="USAC random states per pair: recall is their mean, spread reported (default 5)",
    )
    p.add_argument(
        "--detector-weights",
        type=Path,
        default=None,
        help="WindowNet checkpoint for the OGuL methods' object stage (default: the shipped one)",
    )
    a = p.parse_args(argv)
    if a.ransac_states < 1:
        p.error(f"--ransac-states must be at least 1, got {a.ransac_states}")
    methods = [m for m in a.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"unknown methods {unknown}; choose from {sorted(METHODS)}")
    pairs = a.pairs.split(",") if a.pairs else None
    return run(
        a.root,
        a.out,
        methods,
        a.weights_dir,
        a.work_dir,
        pairs,
        a.night_pairs,
        a.diagnose,
        a.ransac_states,
        a.detector_weights,
    )
