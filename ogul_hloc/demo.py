"""The built-in demo: generate the synthetic day-night city and localize its queries with
several matchers side by side (the paper's table 1 in miniature)."""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

from . import evaluate, logger, pipeline

_OGUL = {"features": "sift", "matcher": "ogul", "objects": "windownet-raw"}


def _ablation(matcher: dict | None = None, objects: dict | None = None, tag: str = "") -> dict:
    conf = dict(_OGUL)
    if matcher:
        conf["matcher"] = {"preset": "ogul", "output": f"matches-ogul-{tag}", "model": matcher}
    if objects:
        conf["objects"] = {
            "preset": "windownet-raw",
            "output": f"objects-windownet-raw-{tag}",
            **objects,
        }
    return conf


DEMO_METHODS = {
    "sift+nn-mutual": {"features": "sift", "matcher": "NN-mutual"},
    "sift+nn-ratio": {"features": "sift", "matcher": "NN-ratio"},
    "sift+adalam": {"features": "sift", "matcher": "adalam"},
    "sift+ogul": dict(_OGUL),
    # ablations (paper tables 2-4 and the additions beyond the paper)
    "sift+ogul-O": _ablation(objects={"geometry": {"sources": ["O"]}}, tag="O"),
    "sift+ogul-OA": _ablation(objects={"geometry": {"sources": ["OA"]}}, tag="OA"),
    "sift+ogul-R": _ablation(objects={"geometry": {"sources": ["R"]}}, tag="R"),
    "sift+ogul-RA": _ablation(objects={"geometry": {"sources": ["RA"]}}, tag="RA"),
    "sift+ogul-VP": _ablation(matcher={"vp_constraint": True}, tag="VP"),
    "sift+ogul-noadd": _ablation(matcher={"additional_matches": False}, tag="noadd"),
    "sift+ogul-nocheck": _ablation(matcher={"nn_check": False}, tag="nocheck"),
    "sift+ogul-refine": _ablation(matcher={"refine_guided": True}, tag="refine"),
    "sift+ogul-paper": _ablation(
        matcher={"nn_check": False, "keep_confident_nn": False}, tag="paper"
    ),
    "sift+ogul-mser": dict(_OGUL, objects="mser-raw"),
    "sift+ogul-aliked-desc": dict(_OGUL, objects="windownet-aliked"),
}
DEFAULT_METHODS = ("sift+nn-mutual", "sift+nn-ratio", "sift+ogul")


def find_shared_weights() -> Path | None:
    """../shared/weights beside the checkout, when present."""
    cand = Path(__file__).resolve().parents[2] / "shared" / "weights"
    return cand if cand.is_dir() else None


def main(
    out: str | Path,
    methods: list[str] | tuple[str, ...] = DEFAULT_METHODS,
    city: str | dict = "default",
    weights_dir: str | Path | None = None,
) -> dict:
    """Generate (or reuse) the city under out/city and run each method; write results.json."""
    from .synth import CITY_CONFS, generate_city

    out = Path(out)
    city_dir = out / "city"
    city_conf = copy.deepcopy(CITY_CONFS[city]) if isinstance(city, str) else city
    t = time.time()
    if not (city_dir / "scene.json").exists():
        generate_city(city_dir, city_conf)
    logger.info("City ready in %.1f s: %s", time.time() - t, city_dir)
    weights_dir = weights_dir or find_shared_weights()
    summaries = {}
    for method in methods:
        if method not in DEMO_METHODS:
            raise KeyError(f"Unknown demo method '{method}'; choose from {sorted(DEMO_METHODS)}")
        conf = dict(DEMO_METHODS[method], name=method, weights_dir=weights_dir)
        logger.info("=== %s ===", method)
        summaries[method] = pipeline.run(conf, city_dir, out / "outputs")
    results = {
        "methods": {
            m: {
                cond: {
                    "recall": s[cond]["recall"],
                    "num": s[cond]["num"],
                    "median_t": s[cond]["median_t"],
                    "median_R": s[cond]["median_R"],
                }
                for cond in ("day", "night")
                if cond in s
            }
            | {"timings": s["timings"], "num_points3D": s["num_points3D"]}
            for m, s in summaries.items()
        },
        "thresholds": [list(t) for t in evaluate.THRESHOLDS],
    }
    (out / "results.json").write_text(json.dumps(results, indent=2))
    table = evaluate.format_table(summaries)
    print(table)
    (out / "results.txt").write_text(table + "\n")
    return results
