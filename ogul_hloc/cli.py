"""The ``ogul`` command line: demo, pipeline stages, and benchmarks."""

from __future__ import annotations

import argparse
import copy
import importlib
import sys
from pathlib import Path

from .utils.errors import USER_ERROR_STATUS, USER_ERRORS, error_line
from .utils.weights import add_weights_option

# command: (module, one-line description); `ogul --help` lists them in this order
COMMANDS = {
    "demo": (None, "synthetic day-night city, every method localized, the recall table"),
    "run": (None, "a pipeline preset on a dataset, or your own photos (--images, --queries)"),
    "generate-city": (None, "write a synthetic city (images, reference model, GT poses)"),
    "extract": ("ogul_hloc.extract_features", "local features of a folder into features.h5"),
    "detect": ("ogul_hloc.detect_objects", "windows: boxes, VPs and box descriptors, objects.h5"),
    "match": ("ogul_hloc.match_features", "match a pairs file into matches.h5 (NN, AdaLAM, OGuL)"),
    "triangulate": ("ogul_hloc.triangulation", "a reference model from known poses and matches"),
    "localize": ("ogul_hloc.localize_sfm", "queries against a model: 2D-3D matches and PnP"),
    "evaluate": ("ogul_hloc.evaluate", "recall of localization results at pose thresholds"),
    "pairs-exhaustive": ("ogul_hloc.pairs_from_exhaustive", "all pairs of an image list"),
    "pairs-poses": ("ogul_hloc.pairs_from_poses", "pairs of the images nearest in pose"),
    "pairs-retrieval": ("ogul_hloc.pairs_from_retrieval", "pairs from a vocabulary tree"),
    "reconstruct": ("ogul_hloc.reconstruction", "structure-from-motion from unposed photos"),
    "benchmark": (None, "measurements that print tables: ogul benchmark NAME --help"),
}
STAGES = {name: module for name, (module, _) in COMMANDS.items() if module is not None}
# `ogul benchmark NAME` runs ogul_hloc/benchmarks/NAME.py ('-' in NAME for '_')
BENCHMARKS = {
    "wxbs": "WxBS night/day and day/day F-recall, methods side by side",
    "speed": "OGuL against NN time per pair (keypoints x boxes)",
    "matching-speed": "our NN matcher against kornia's match_smnn",
    "detection": "window detectors: AP50 and recall50, day and night",
    "object-speed": "time of each step of the object stage",
    "geometry": "vanishing points, plane columns, box adjustment",
    "guided": "guided matching with a simulated box homography",
    "faults": "kill -9 and bad inputs: stores stay readable, errors one line",
    "scale": "the stages on 1, 2, ... Ray workers, Aachen projection",
    "homography": "hundreds of real facade pairs under known homographies: H recall, safety",
}
TINY_NOTE = (
    "ogul demo: --city tiny is a smoke test (6 database images of 320x240, 2 + 2 queries): "
    "it checks that every stage runs, and its recalls mean nothing (mostly 0); the table to "
    "read is the default city's (ogul demo --out DIR)"
)


def _demo(argv: list[str]) -> int:
    from . import demo
    from .synth import CITY_CONFS

    p = argparse.ArgumentParser(prog="ogul demo", description=demo.main.__doc__)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(demo.DEFAULT_METHODS))
    p.add_argument(
        "--city",
        default="default",
        choices=sorted(CITY_CONFS),
        help="default (40 + 20 + 20 images), large (60 + 60 queries) or tiny (a smoke test)",
    )
    add_weights_option(p)
    p.add_argument(
        "--seeds", default=None, help="comma-separated city seeds: one city each, mean and spread"
    )
    p.add_argument(
        "--pairs", default="poses", choices=("poses", "retrieval"), help="how queries are paired"
    )
    p.add_argument(
        "--ransac-states",
        type=int,
        default=1,
        help="localize every query N times (PnP RANSAC seeds 0..N-1, same matches and model); "
        "the table gives the mean recall over the states",
    )
    p.add_argument(
        "--detector-weights",
        type=Path,
        default=None,
        help="a WindowNet checkpoint for the OGuL methods' object stage (default: the shipped "
        "one); its boxes go to a store of their own",
    )
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    a = p.parse_args(argv)
    if a.ransac_states < 1:
        p.error("--ransac-states must be at least 1")
    if a.detector_weights is not None and not a.detector_weights.is_file():
        raise FileNotFoundError(f"--detector-weights {a.detector_weights}: no such file")
    seeds = [int(x) for x in a.seeds.split(",") if x] if a.seeds else None
    methods = [m for m in a.methods.split(",") if m]
    demo.main(
        a.out,
        methods,
        a.city,
        a.weights_dir,
        seeds,
        a.pairs,
        a.verbose,
        a.ransac_states,
        a.detector_weights,
    )
    if a.city == "tiny":  # beside the table it qualifies
        print(TINY_NOTE)
    return 0


def _run(argv: list[str]) -> int:
    from . import pipeline
    from .config import load_conf

    p = argparse.ArgumentParser(
        prog="ogul run",
        description="Run a pipeline preset on an hloc-layout dataset (--dataset), or localize "
        "query photos against a model reconstructed from unposed photos (--images, --queries).",
    )
    p.add_argument(
        "--conf", default="sift+ogul", help="pipeline preset (sift+ogul, ...) or a YAML/JSON file"
    )
    p.add_argument("--dataset", type=Path, help="images/, sfm_reference/, queries_with_intrinsics")
    p.add_argument("--images", type=Path, help="folder of database (day) photos")
    p.add_argument("--queries", type=Path, help="folder of query photos to localize")
    p.add_argument("--outputs", type=Path, required=True)
    add_weights_option(p)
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
        print(
            f"ogul {' '.join(argv[:2] if argv[:1] == ['benchmark'] else argv[:1])}: error: "
            f"{error_line(e)} (--debug shows the traceback)",
            file=sys.stderr,
        )
        return USER_ERROR_STATUS


def _usage(title: str, table: dict[str, str]) -> str:
    """A usage line and one line per command with its description."""
    width = max(map(len, table)) + 2
    return "\n".join([title, *(f"  {name:<{width}}{text}" for name, text in table.items())])


def _dispatch(argv: list[str]) -> int:
    commands = {name: text for name, (_, text) in COMMANDS.items()}
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands:
        print(_usage("usage: ogul COMMAND [options] [--debug]   (ogul COMMAND --help)", commands))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"ogul: error: unknown command {argv[0]!r}", file=sys.stderr)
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
            print(_usage("usage: ogul benchmark NAME [options]", BENCHMARKS))
            return 0 if rest[:1] in (["-h"], ["--help"]) else 2
        module = importlib.import_module(f"ogul_hloc.benchmarks.{rest[0].replace('-', '_')}")
        module.cli(rest[1:])
        return 0
    importlib.import_module(STAGES[cmd]).cli(rest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
