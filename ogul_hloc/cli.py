"""The ``ogul`` command line: demo, pipeline stages, and benchmarks."""

from __future__ import annotations

import argparse
import copy
import importlib
import sys
from pathlib import Path

STAGES = {
    "extract": "ogul_hloc.extract_features",
    "match": "ogul_hloc.match_features",
    "triangulate": "ogul_hloc.triangulation",
    "localize": "ogul_hloc.localize_sfm",
    "evaluate": "ogul_hloc.evaluate",
    "detect": "ogul_hloc.detect_objects",
    "pairs-exhaustive": "ogul_hloc.pairs_from_exhaustive",
    "pairs-poses": "ogul_hloc.pairs_from_poses",
    "pairs-retrieval": "ogul_hloc.pairs_from_retrieval",
    "reconstruct": "ogul_hloc.reconstruction",
}
# `ogul benchmark NAME` runs ogul_hloc/benchmarks/NAME.py ('-' in NAME for '_')
BENCHMARKS = (
    "wxbs",
    "speed",
    "matching-speed",
    "detection",
    "object-speed",
    "geometry",
    "guided",
    "faults",
    "scale",
    "homography",
)
# errors of the user's input: bad or missing files, refused resumes, locked stores
USER_ERRORS = (ValueError, OSError)
USER_ERROR_STATUS = 2


def _demo(argv: list[str]) -> int:
    from . import demo
    from .synth import CITY_CONFS

    p = argparse.ArgumentParser(prog="ogul demo", description=demo.main.__doc__)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(demo.DEFAULT_METHODS))
    p.add_argument("--city", default="default", choices=sorted(CITY_CONFS))
    p.add_argument("--weights-dir", type=Path, default=None)
    p.add_argument(
        "--seeds", default=None, help="comma-separated city seeds: one city each, mean and spread"
    )
    p.add_argument(
        "--pairs", default="poses", choices=("poses", "retrieval"), help="how queries are paired"
    )
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    a = p.parse_args(argv)
    seeds = [int(x) for x in a.seeds.split(",") if x] if a.seeds else None
    methods = [m for m in a.methods.split(",") if m]
    demo.main(a.out, methods, a.city, a.weights_dir, seeds, a.pairs, a.verbose)
    return 0


def _run(argv: list[str]) -> int:
    from . import pipeline
    from .config import load_conf

    p = argparse.ArgumentParser(
        prog="ogul run",
        description="Run a pipeline preset on an hloc-layout dataset (--dataset), or localize "
        "query photos against a model reconstructed from unposed photos (--images, --queries).",
    )
    p.add_argument("--conf", default="sift-ogul", help="preset name in confs/ or a YAML/JSON file")
    p.add_argument("--dataset", type=Path, help="images/, sfm_reference/, queries_with_intrinsics")
    p.add_argument("--images", type=Path, help="folder of database (day) photos")
    p.add_argument("--queries", type=Path, help="folder of query photos to localize")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument(
        "--weights-dir", type=Path, default=None, help="folder holding aliked/ (else downloaded)"
    )
    p.add_argument("--num-loc", type=int, default=10, help="retrieved database images per query")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    p.add_argument("--workers", type=int, default=None, help="Ray workers of extract/detect/match")
    p.add_argument("--ray-address", default=None, help="none: a local Ray; auto: the cluster's")
    a = p.parse_args(argv)
    if (a.dataset is None) == (a.images is None or a.queries is None):
        p.error("give --dataset, or both --images and --queries")
    conf = load_conf(a.conf)
    if a.weights_dir is not None:
        conf["weights_dir"] = str(a.weights_dir)
    if a.workers is not None:
        conf["workers"] = a.workers
    if a.ray_address is not None:
        conf["ray_address"] = a.ray_address
    conf["verbose"] = a.verbose or conf.get("verbose", False)
    if a.dataset is not None:
        pipeline.run(conf, a.dataset, a.outputs)
    else:
        pipeline.run_photos(
            conf, a.images, a.queries, a.outputs, num_loc_matched=a.num_loc, verbose=a.verbose
        )
    return 0


def _generate(argv: list[str]) -> int:
    from .synth import CITY_CONFS, generate_city

    p = argparse.ArgumentParser(prog="ogul generate-city")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--size", default="default", choices=sorted(CITY_CONFS))
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    conf = copy.deepcopy(CITY_CONFS[a.size])
    conf["seed"] = a.seed
    generate_city(a.out, conf)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ogul``: user errors print one line and exit 2 (``--debug``: traceback)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"ogul {' '.join(argv[:1])}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        if debug:
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(
            f"ogul {' '.join(argv[:2] if argv[:1] == ['benchmark'] else argv[:1])}: error: "
            f"{message} (--debug shows the traceback)",
            file=sys.stderr,
        )
        return USER_ERROR_STATUS


def _dispatch(argv: list[str]) -> int:
    commands = ["demo", "run", "generate-city", *STAGES, "benchmark"]
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands:
        print("usage: ogul {" + ",".join(commands) + "} [options] [--debug]")
        print("       ogul benchmark {" + ",".join(BENCHMARKS) + "} [options] [--debug]")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "demo":
        return _demo(rest)
    if cmd == "run":
        return _run(rest)
    if cmd == "generate-city":
        return _generate(rest)
    if cmd == "benchmark":
        if not rest or rest[0] not in BENCHMARKS:
            print("usage: ogul benchmark {" + ",".join(BENCHMARKS) + "} [options]")
            return 2
        module = importlib.import_module(f"ogul_hloc.benchmarks.{rest[0].replace('-', '_')}")
        module.cli(rest[1:])
        return 0
    importlib.import_module(STAGES[cmd]).cli(rest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
