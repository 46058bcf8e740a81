"""The built-in demo: generate the synthetic day-night city and localize its queries with
several matchers side by side (the paper's table 1 in miniature)."""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from . import detect_objects, evaluate, logger, pipeline
from .methods import method_conf

OBJECTS = "windownet-raw"  # object preset of the OGuL methods: weight-free box descriptors
DEFAULT_METHODS = ("sift+nn-mutual", "sift+nn-ratio", "sift+ogul")


def run_city(
    out: Path,
    methods: list[str] | tuple[str, ...],
    city_conf: dict,
    weights_dir: str | Path | None = None,
    pairs: str = "poses",
    verbose: bool = False,
    ransac_states: int = 1,
    detector_weights: str | Path | None = None,
) -> dict[str, dict]:
    """Generate (or reuse) one city under out/city and run each method; method -> summary.

    ``pairs``: query pairs from the ground-truth poses ("poses") or retrieved ("retrieval").
    ``ransac_states``: each query localized with PnP seeds 0..N-1 on the same matches and model.
    ``detector_weights``: the WindowNet checkpoint of the OGuL methods' object stage (None:
    the shipped one), whose boxes go to a store of their own.
    """
    from .synth import generate_city

    confs = {}
    for method in methods:
        conf = dict(method_conf(method, OBJECTS), name=method, weights_dir=weights_dir)
        if detector_weights is not None and (objects := pipeline.resolve(conf)["objects"]):
            conf["objects"] = detect_objects.with_detector_weights(objects, detector_weights)
        conf["pairs"] = {"query": pairs}
        conf["localization"] = {**conf.get("localization", {}), "ransac_states": ransac_states}
        conf["verbose"] = verbose
        pipeline.check_weights(pipeline.resolve(conf))  # every method's, before any work
        confs[method] = conf
    city_dir = out / "city"
    t = time.time()
    if not (city_dir / "scene.json").exists():
        generate_city(city_dir, city_conf)
    logger.info("City ready in %.1f s: %s", time.time() - t, city_dir)
    summaries = {}
    for method, conf in confs.items():
        logger.info("=== %s ===", method)
        summaries[method] = pipeline.run(conf, city_dir, out / "outputs")
    return summaries


def _results(summaries: dict[str, dict]) -> dict:
    """The results.json content of one city: recall and median errors per method."""
    keys = ("recall", "num", "median_t", "median_R")
    methods = {}
    for m, s in summaries.items():
        methods[m] = {c: {k: s[c][k] for k in keys} for c in ("day", "night") if c in s}
        methods[m] |= {"timings": s["timings"], "num_points3D": s["num_points3D"]}
        if "retrieval_recall" in s:
            methods[m]["retrieval_recall"] = s["retrieval_recall"]
        if "ransac_states" in s:  # the keys above are state 0's
            methods[m]["ransac_states"] = s["ransac_states"]
    return {"methods": methods, "thresholds": [list(t) for t in evaluate.THRESHOLDS]}


def _judged(summary: dict, cond: str) -> dict | None:
    """A method's summary of one condition: the mean over RANSAC states where there are several."""
    return summary.get("ransac_states", summary).get(cond)


def seed_statistics(per_seed: dict[int, dict[str, dict]]) -> dict[str, dict]:
    """Mean, standard deviation, min and max over seeds of each method's recall (percent)."""
    methods = next(iter(per_seed.values())).keys()
    out: dict[str, dict] = {}
    for m in methods:
        out[m] = {}
        for cond in ("day", "night"):
            rec = [_judged(s[m], cond)["recall"] for s in per_seed.values() if cond in s[m]]
            if not rec:
                continue
            r = 100 * np.asarray(rec, float)
            out[m][cond] = {
                "mean": r.mean(0).tolist(),
                "std": r.std(0).tolist(),
                "min": r.min(0).tolist(),
                "max": r.max(0).tolist(),
                "num_seeds": len(rec),
            }
    return out


def format_city_table(summaries: dict[str, dict]) -> str:
    """The recall table of one city, with the retrieval recall when pairs were retrieved."""
    states = next(
        (s["ransac_states"]["seeds"] for s in summaries.values() if "ransac_states" in s), None
    )
    rows = {m: {c: _judged(s, c) for c in ("day", "night") if c in s} for m, s in summaries.items()}
    table = evaluate.format_table(rows)
    if states is not None:
        table = f"mean over PnP RANSAC seeds {states}\n" + table
    rec = next((s["retrieval_recall"] for s in summaries.values() if "retrieval_recall" in s), None)
    if rec is not None:
        cells = [
            f"{g} " + " / ".join(f"{k} {v:.2f}" for k, v in r.items() if k != "num")
            for g, r in rec.items()
        ]
        table += "\nretrieval recall (vs pose-based pairs): " + "; ".join(cells)
    return table


def format_seed_table(stats: dict[str, dict], seeds: list[int]) -> str:
    """A text table of the mean ± std recall over seeds, per method and condition."""
    head = " / ".join(f"{t}m,{r}°" for t, r in evaluate.THRESHOLDS)
    lines = [f"mean ± std over seeds {seeds}: recall (%) at {head}"]
    for m, conds in stats.items():
        for cond, st in conds.items():
            cells = " / ".join(f"{mu:5.1f} ± {sd:4.1f}" for mu, sd in zip(st["mean"], st["std"]))
            lines.append(f"{m:<24} {cond:<6} {cells}")
    return "\n".join(lines)


def main(
    out: str | Path,
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    city: str | dict = "default",
    weights_dir: str | Path | None = None,
    seeds: list[int] | tuple[int, ...] | None = None,
    pairs: str = "poses",
    verbose: bool = False,
    ransac_states: int = 1,
    detector_weights: str | Path | None = None,
) -> dict:
    """Generate (or reuse) the city under out/city and run each method; write results.json.

    With ``seeds``, one city per seed (out/seed{N}/, the city conf's seed replaced) and the
    mean / spread over seeds in out/results.json ("seeds") and out/results.txt. ``pairs``:
    "poses" (query pairs from the ground-truth poses) or "retrieval" (vocabulary tree; the
    retrieval recall is reported beside the table). ``verbose``: COLMAP's own log lines.
    ``ransac_states`` N > 1: every query localized N times (PnP seeds 0..N-1, same matches and
    model); the tables give the mean recall over the states, results.json each state's.
    ``detector_weights``: a WindowNet checkpoint for the OGuL methods' object stage.
    """
    from .synth import CITY_CONFS

    out = Path(out)
    city_conf = copy.deepcopy(CITY_CONFS[city]) if isinstance(city, str) else dict(city)
    if not seeds:
        results = _results(
            summaries := run_city(
                out,
                methods,
                city_conf,
                weights_dir,
                pairs,
                verbose,
                ransac_states,
                detector_weights,
            )
        )
        table = format_city_table(summaries)
    else:
        per_seed, tables = {}, []
        for seed in seeds:
            sub = out / f"seed{seed}"
            city_s = {**city_conf, "seed": seed}
            per_seed[seed] = run_city(
                sub, methods, city_s, weights_dir, pairs, verbose, ransac_states, detector_weights
            )
            (sub / "results.json").write_text(json.dumps(_results(per_seed[seed]), indent=2))
            tables.append(f"seed {seed}\n" + format_city_table(per_seed[seed]))
        stats = seed_statistics(per_seed)
        results = {"seeds": list(seeds), "statistics": stats}
        results["per_seed"] = {str(s): _results(v) for s, v in per_seed.items()}
        table = "\n\n".join([*tables, format_seed_table(stats, list(seeds))])
    results["ransac_states"] = int(ransac_states)
    results["detector_weights"] = None if detector_weights is None else str(detector_weights)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(table)
    (out / "results.txt").write_text(table + "\n")
    return results
