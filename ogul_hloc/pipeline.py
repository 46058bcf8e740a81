"""A whole localization pipeline from one config dict: extract, pair, match, triangulate,
localize, evaluate. ``matcher: ogul`` swaps the matcher and adds the object stage."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pycolmap

from . import (
    detect_objects,
    evaluate,
    extract_features,
    localize_sfm,
    logger,
    match_features,
    pairs_from_poses,
    triangulation,
)
from .config import load_conf, resolve_stage_conf
from .utils.base_model import merge_confs
from .utils.parsers import parse_image_list

default_pipeline_conf: dict[str, Any] = {
    "name": None,
    "features": "sift",
    "matcher": "NN-mutual",
    "objects": None,
    "weights_dir": None,
    "pairs": {"db_num_matched": 8, "query_num_matched": 5, "rotation_threshold": 60.0},
    "triangulation": {"max_error": 4.0},
    "localization": {"ransac_thresh": 12.0},
    "night_key": "night",
}


def apply_weights_dir(features: dict, objects: dict | None, weights_dir) -> None:
    """Point ALIKED features / box descriptors without weights at weights_dir/aliked.

    Without weights_dir they are left alone: ``utils.weights`` then looks at $OGUL_WEIGHTS_DIR
    or lets kornia download them.
    """
    if not weights_dir:
        return
    model = features.get("model", {})
    if model.get("name") == "aliked" and model.get("weights") is None:
        model["weights"] = str(Path(weights_dir) / "aliked")
    desc = (objects or {}).get("descriptor", {})
    if desc.get("backbone") == "aliked" and desc.get("weights") is None:
        name = desc.get("model_name", "aliked-n16")
        desc["weights"] = str(Path(weights_dir) / "aliked" / f"{name}.pth")


def resolve(conf: dict | str) -> dict:
    """Fill a pipeline config (dict or preset name) with defaults and expand stage presets."""
    if isinstance(conf, (str, Path)):
        conf = load_conf(conf)
    conf = merge_confs(default_pipeline_conf, conf)
    conf["features"] = resolve_stage_conf(conf["features"], extract_features.confs, "features")
    conf["matcher"] = resolve_stage_conf(conf["matcher"], match_features.confs, "matcher")
    if conf["matcher"]["model"]["name"] == "ogul" and conf["objects"] is None:
        conf["objects"] = "windownet-aliked"
    if conf["objects"] is not None:
        conf["objects"] = resolve_stage_conf(conf["objects"], detect_objects.confs, "objects")
    apply_weights_dir(conf["features"], conf["objects"], conf["weights_dir"])
    if conf["name"] is None:
        conf["name"] = f"{conf['features']['output']}+{conf['matcher']['output']}"
    return conf


class _Timer:
    """Wall time of each named stage: ``with timer("extract"): ...``."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t = time.time()
        yield
        self.timings[stage] = time.time() - t


def _pairs(conf: dict, reference, dataset: Path, outputs: Path) -> tuple[Path, Path]:
    """Database pairs from the reference poses; query pairs from the dataset's retrieval file
    (``pairs_query.txt``) or else from the ground-truth poses."""
    pc = conf["pairs"]
    sfm_pairs = pairs_from_poses.main(
        reference,
        outputs / f"pairs-db-poses{pc['db_num_matched']}.txt",
        pc["db_num_matched"],
        rotation_threshold=pc["rotation_threshold"],
    )
    if (dataset / "pairs_query.txt").exists():
        return sfm_pairs, dataset / "pairs_query.txt"
    gt_file = dataset / "gt_poses.txt"
    if not gt_file.exists():
        raise FileNotFoundError(
            f"{dataset} has neither pairs_query.txt (retrieval) nor gt_poses.txt to pair queries"
        )
    loc_pairs = outputs / f"pairs-query-poses{pc['query_num_matched']}.txt"
    pairs_from_poses.main(
        reference,
        loc_pairs,
        pc["query_num_matched"],
        query_poses=gt_file,
        rotation_threshold=pc["rotation_threshold"],
    )
    return sfm_pairs, loc_pairs


def run(conf: dict | str, dataset: str | Path, outputs: str | Path) -> dict:
    """Run the pipeline on an hloc-layout dataset folder; returns the evaluation summary.

    dataset holds ``images/``, ``sfm_reference/`` (COLMAP model with the reference poses),
    ``queries_with_intrinsics.txt`` and optionally ``gt_poses.txt``.
    """
    conf = resolve(conf)
    dataset, outputs = Path(dataset), Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    images = dataset / "images"
    reference = pycolmap.Reconstruction(str(dataset / "sfm_reference"))
    queries_file = dataset / "queries_with_intrinsics.txt"
    queries = [n for n, _ in parse_image_list(queries_file, with_intrinsics=True)]
    names = sorted(im.name for im in reference.images.values()) + queries
    timer = _Timer()
    fconf, mconf, oconf = conf["features"], conf["matcher"], conf["objects"]
    with timer("extract"):
        features = extract_features.main(
            fconf, images, image_list=names, feature_path=outputs / f"{fconf['output']}.h5"
        )
    tag = f"{fconf['output']}_{mconf['output']}"
    if oconf is not None:
        out = outputs / f"{oconf.get('output', 'objects')}.h5"
        with timer("objects"):
            objects = detect_objects.main(oconf, images, image_list=names, objects_path=out)
        mconf["model"]["objects"] = str(objects)
        tag += f"_{oconf.get('output', 'objects')}"  # matches depend on the boxes too
    sfm_pairs, loc_pairs = _pairs(conf, reference, dataset, outputs)
    with timer("match_db"):
        sfm_matches = match_features.main(
            mconf, sfm_pairs, features, matches=outputs / f"{tag}_db.h5"
        )
    with timer("triangulate"):
        sfm = triangulation.main(
            outputs / f"sfm_{tag}",
            reference,
            images,
            sfm_pairs,
            features,
            sfm_matches,
            max_error=conf["triangulation"]["max_error"],
        )
    with timer("match_query"):
        loc_matches = match_features.main(
            mconf, loc_pairs, features, matches=outputs / f"{tag}_query.h5"
        )
    with timer("localize"):
        results = localize_sfm.main(
            sfm,
            queries_file,
            loc_pairs,
            features,
            loc_matches,
            outputs / f"results_{tag}.txt",
            ransac_thresh=conf["localization"]["ransac_thresh"],
        )
    summary: dict[str, Any] = {"name": conf["name"], "results": str(results)}
    summary["timings"] = timer.timings
    gt_file = dataset / "gt_poses.txt"
    if gt_file.exists():
        summary.update(evaluate.main(results, gt_file, conf["night_key"]))
    summary["num_points3D"] = sfm.num_points3D()
    (outputs / f"summary_{tag}.json").write_text(json.dumps(summary, indent=2, default=str))
    logger.info("Stage times: %s", {k: round(v, 2) for k, v in timer.timings.items()})
    return summary
