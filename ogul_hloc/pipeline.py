"""A whole localization pipeline from one config dict: extract, pair, match, triangulate,
localize, evaluate. ``matcher: ogul`` swaps the matcher and adds the object stage."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pycolmap

from . import (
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


def apply_weights_dir(features: dict, objects: dict | None, weights_dir) -> list[str]:
    """Point ALIKED features / box descriptors without weights at weights_dir/aliked.

    Returns what still has no weights path (empty when everything is set).
    """
    missing = []
    model = features.get("model", {})
    if model.get("name") == "aliked" and model.get("weights") is None:
        if weights_dir:
            model["weights"] = str(Path(weights_dir) / "aliked")
        else:
            missing.append("ALIKED local features")
    desc = (objects or {}).get("descriptor", {})
    if desc.get("backbone") == "aliked" and desc.get("weights") is None:
        if weights_dir:
            name = desc.get("model_name", "aliked-n16")
            desc["weights"] = str(Path(weights_dir) / "aliked" / f"{name}.pth")
        else:
            missing.append("ALIKED box descriptors")
    return missing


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
        from . import detect_objects

        conf["objects"] = resolve_stage_conf(conf["objects"], detect_objects.confs, "objects")
    # without weights_dir, ALIKED looks for its weights itself (and says where it looked)
    apply_weights_dir(conf["features"], conf["objects"], conf["weights_dir"])
    if conf["name"] is None:
        conf["name"] = f"{conf['features']['output']}+{conf['matcher']['output']}"
    return conf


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
    db_names = sorted(im.name for im in reference.images.values())
    timings: dict[str, float] = {}

    t = time.time()
    features = extract_features.main(
        conf["features"],
        images,
        image_list=db_names + queries,
        feature_path=outputs / f"{conf['features']['output']}.h5",
    )
    timings["extract"] = time.time() - t

    objects_path = None
    if conf["objects"] is not None:
        from . import detect_objects

        t = time.time()
        objects_path = detect_objects.main(
            conf["objects"],
            images,
            image_list=db_names + queries,
            objects_path=outputs / f"{conf['objects'].get('output', 'objects')}.h5",
        )
        timings["objects"] = time.time() - t
        conf["matcher"]["model"]["objects"] = str(objects_path)
        if conf["matcher"]["model"]["name"] == "ogul":  # image evidence of the homographies
            conf["matcher"]["model"].setdefault("images", str(images))

    pc = conf["pairs"]
    sfm_pairs = pairs_from_poses.main(
        reference,
        outputs / f"pairs-db-poses{pc['db_num_matched']}.txt",
        pc["db_num_matched"],
        rotation_threshold=pc["rotation_threshold"],
    )
    gt_file = dataset / "gt_poses.txt"
    loc_pairs = outputs / f"pairs-query-poses{pc['query_num_matched']}.txt"
    if (dataset / "pairs_query.txt").exists():
        loc_pairs = dataset / "pairs_query.txt"
    elif gt_file.exists():
        pairs_from_poses.main(
            reference,
            loc_pairs,
            pc["query_num_matched"],
            query_poses=gt_file,
            rotation_threshold=pc["rotation_threshold"],
        )
    else:
        raise FileNotFoundError(
            f"{dataset} has neither pairs_query.txt (retrieval) nor gt_poses.txt to pair queries"
        )

    tag = f"{conf['features']['output']}_{conf['matcher']['output']}"
    if conf["objects"] is not None:  # matches depend on the boxes too
        tag += f"_{conf['objects'].get('output', 'objects')}"
    t = time.time()
    sfm_matches = match_features.main(
        conf["matcher"], sfm_pairs, features, matches=outputs / f"{tag}_db.h5"
    )
    timings["match_db"] = time.time() - t
    t = time.time()
    sfm = triangulation.main(
        outputs / f"sfm_{tag}",
        reference,
        images,
        sfm_pairs,
        features,
        sfm_matches,
        max_error=conf["triangulation"]["max_error"],
    )
    timings["triangulate"] = time.time() - t
    t = time.time()
    loc_matches = match_features.main(
        conf["matcher"], loc_pairs, features, matches=outputs / f"{tag}_query.h5"
    )
    timings["match_query"] = time.time() - t
    t = time.time()
    results = localize_sfm.main(
        sfm,
        queries_file,
        loc_pairs,
        features,
        loc_matches,
        outputs / f"results_{tag}.txt",
        ransac_thresh=conf["localization"]["ransac_thresh"],
    )
    timings["localize"] = time.time() - t
    summary: dict[str, Any] = {"name": conf["name"], "results": str(results), "timings": timings}
    if gt_file.exists():
        summary.update(evaluate.main(results, gt_file, conf["night_key"]))
    summary["num_points3D"] = sfm.num_points3D()
    (outputs / f"summary_{tag}.json").write_text(json.dumps(summary, indent=2, default=str))
    logger.info("Stage times: %s", {k: round(v, 2) for k, v in timings.items()})
    return summary
