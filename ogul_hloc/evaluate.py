"""Evaluate localization results against ground-truth poses (recall at thresholds)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import logger
from .utils.geometry import rotation_translation_error
from .utils.parsers import parse_poses, qt_to_rigid

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def pose_errors(results: str | Path, gt: str | Path) -> dict[str, tuple[float, float]]:
    """Per query (translation m, rotation deg) error; a query missing from results is inf."""
    est = parse_poses(results)
    ref = parse_poses(gt)
    errors = {}
    for name, (qg, tg) in ref.items():
        if name not in est:
            errors[name] = (np.inf, np.inf)
            continue
        qe, te = est[name]
        Re = qt_to_rigid(qe, te).rotation.matrix()
        Rg = qt_to_rigid(qg, tg).rotation.matrix()
        errors[name] = rotation_translation_error(Re, np.asarray(te), Rg, np.asarray(tg))
    return errors


def summarize(
    errors: dict[str, tuple[float, float]],
    thresholds: Sequence[tuple[float, float]] = THRESHOLDS,
) -> dict:
    """Recall at each (m, deg) threshold and median errors of a set of queries."""
    if not errors:
        return {"num": 0, "recall": [0.0] * len(thresholds), "median_t": None, "median_R": None}
    e = np.array(list(errors.values()), dtype=float)
    recall = [float(np.mean((e[:, 0] <= t) & (e[:, 1] <= r))) for t, r in thresholds]
    return {
        "num": int(len(e)),
        "recall": recall,
        "median_t": float(np.median(e[:, 0])),
        "median_R": float(np.median(e[:, 1])),
    }


def split_day_night(names: Iterable[str], night_key: str = "night") -> dict[str, list[str]]:
    """Split query names into day and night by a substring of the name."""
    names = list(names)
    return {
        "day": [n for n in names if night_key not in n],
        "night": [n for n in names if night_key in n],
    }


def main(
    results: str | Path, gt: str | Path, night_key: str = "night", out: Path | None = None
) -> dict[str, Any]:
    """Recall at (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°) and median errors, day and night."""
    errors = pose_errors(results, gt)
    summary = {"all": summarize(errors)}
    for cond, names in split_day_night(errors, night_key).items():
        summary[cond] = summarize({n: errors[n] for n in names})
    for cond in ("day", "night", "all"):
        s = summary[cond]
        if s["num"]:
            logger.info(
                "%5s (%d): %s | median %.3f m %.2f deg",
                cond,
                s["num"],
                " / ".join(f"{100 * r:.1f}" for r in s["recall"]),
                s["median_t"],
                s["median_R"],
            )
    summary["per_query"] = {n: list(map(float, e)) for n, e in errors.items()}
    if out is not None:
        Path(out).write_text(json.dumps(summary, indent=2))
    return summary


def summarize_states(
    errors: list[dict[str, tuple[float, float]]],
    seeds: list[int],
    night_key: str = "night",
    thresholds: Sequence[tuple[float, float]] = THRESHOLDS,
) -> dict:
    """The queries localized at several RANSAC states (one ``pose_errors`` per seed).

    Per query: the fraction of states within each threshold and the median errors over the
    states; per condition: each state's recall, their mean and the median of the queries'
    median errors.
    """
    names = list(errors[0])
    e = np.array([[s[n] for n in names] for s in errors], float).reshape(len(errors), -1, 2)
    th = np.asarray(thresholds, float)
    ok = (e[..., None, 0] <= th[:, 0]) & (e[..., None, 1] <= th[:, 1])  # state, query, thr
    med = np.median(e, axis=0)  # query, (t, R)
    out: dict = {"seeds": [int(s) for s in seeds], "per_query": {}}
    for i, n in enumerate(names):
        out["per_query"][n] = {
            "fraction": ok[:, i].mean(0).tolist(),
            "median_t": float(med[i, 0]),
            "median_R": float(med[i, 1]),
            "errors": e[:, i].tolist(),
        }
    index = {n: i for i, n in enumerate(names)}
    for cond, group in split_day_night(names, night_key).items():
        if not group:
            continue
        sel = [index[n] for n in group]
        rec = ok[:, sel].mean(1)  # state, thr
        out[cond] = {
            "num": len(sel),
            "recall": rec.mean(0).tolist(),
            "recall_states": rec.tolist(),
            "median_t": float(np.median(med[sel, 0])),
            "median_R": float(np.median(med[sel, 1])),
        }
    return out


def format_table(
    rows: dict[str, dict], thresholds: Sequence[tuple[float, float]] = THRESHOLDS
) -> str:
    """A text table of method -> {day, night} recall summaries."""
    head = " / ".join(f"{t}m,{r}°" for t, r in thresholds)
    lines = [f"{'method':<24} {'condition':<6} recall ({head})   median t / R"]
    for method, s in rows.items():
        for cond in ("day", "night"):
            if cond not in s or not s[cond]["num"]:
                continue
            c = s[cond]
            rec = " / ".join(f"{100 * r:5.1f}" for r in c["recall"])
            lines.append(
                f"{method:<24} {cond:<6} {rec}        {c['median_t']:.3f} m / {c['median_R']:.2f}°"
            )
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> dict:
    """Command line of the evaluation stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--results", type=Path, required=True)
    p.add_argument("--gt", type=Path, required=True, help="'name qw qx qy qz tx ty tz' file")
    p.add_argument("--night-key", default="night")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    return main(args.results, args.gt, args.night_key, args.out)
