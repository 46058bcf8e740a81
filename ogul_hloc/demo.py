"""The built-in demo: generate the synthetic day-night city and localize its queries with
several matchers side by side (the paper's table 1 in miniature)."""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

from . import evaluate, logger, pipeline
from .methods import method_conf

OBJECTS = "windownet-raw"  # object preset of the OGuL methods: weight-free box descriptors
DEFAULT_METHODS = ("sift+nn-mutual", "sift+nn-ratio", "sift+ogul")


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
    summaries = {}
    for method in methods:
        conf = dict(method_conf(method, OBJECTS), name=method, weights_dir=weights_dir)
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
