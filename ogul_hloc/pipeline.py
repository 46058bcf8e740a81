"""A whole localization pipeline from one config dict: extract, pair, match, triangulate,
localize, evaluate. A matcher that reads objects (its ``store_inputs``) adds the object stage;
the stores are built by ``orchestrate.Stages``."""

from __future__ import annotations

import json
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
    orchestrate,
    pairs_from_poses,
    parallel,
    triangulation,
)
from .config import load_conf, presets, resolve_stage_conf
from .utils.base_model import merge_confs
from .utils.io import list_images
from .utils.parsers import (
    parse_image_list,
    parse_poses,
    parse_retrieval,
    write_pairs,
    write_poses,
    write_queries_with_intrinsics,
)

# the `default` pipeline preset (ogul_hloc/presets/pipelines.yaml): every conf is merged over it
default_pipeline_conf: dict[str, Any] = presets("pipelines")["default"]


def apply_weights_dir(features: dict, objects: dict | None, weights_dir: str | Path | None) -> None:
    """Point the features' and the box descriptors' weights into weights_dir, as each model's
    class resolves them (``resolve_weights``); a conf's own weights path is kept.

    Without weights_dir they are left alone: ``utils.weights`` then looks at $OGUL_WEIGHTS_DIR
    or lets kornia download them.
    """
    extract_features.resolve_weights(features, weights_dir)
    detect_objects.resolve_weights(objects, weights_dir)


def check_weights(conf: dict) -> None:
    """Fail before the first stage when a resolved config's weights are missing or offline."""
    extract_features.check_weights(conf["features"])
    if conf["objects"] is not None:
        detect_objects.check_weights(conf["objects"])


def resolve(conf: dict | str) -> dict:
    """Fill a pipeline config (dict or preset name) with defaults and expand stage presets;
    a matcher that reads objects gets the conf's object preset (or the default one)."""
    if isinstance(conf, (str, Path)):
        conf = load_conf(conf)
    conf = merge_confs(default_pipeline_conf, conf)
    conf["features"] = resolve_stage_conf(conf["features"], extract_features.confs, "features")
    conf["matcher"] = resolve_stage_conf(conf["matcher"], match_features.confs, "matcher")
    if conf["objects"] is None and orchestrate.needs_objects(conf["matcher"]):
        conf["objects"] = orchestrate.DEFAULT_OBJECTS
    if conf["objects"] is not None:
        conf["objects"] = resolve_stage_conf(conf["objects"], detect_objects.confs, "objects")
    apply_weights_dir(conf["features"], conf["objects"], conf["weights_dir"])
    if conf["name"] is None:
        conf["name"] = f"{conf['features']['output']}+{conf['matcher']['output']}"
    return conf


def stages(
    conf: dict, images: Path, outputs: Path, verbose: bool | None = None
) -> orchestrate.Stages:
    """The ``orchestrate.Stages`` of a resolved config (its Ray settings and verbosity)."""
    verbose = conf["verbose"] if verbose is None else verbose
    return orchestrate.Stages(
        conf["features"],
        conf["matcher"],
        conf["objects"],
        images,
        outputs,
        verbose=verbose,
        ray=ray_kwargs(conf),
    )


def _pose_pairs(
    conf: dict, reference: pycolmap.Reconstruction, dataset: Path, outputs: Path
) -> tuple[Path, Path, bool]:
    """Database pairs from the reference poses; query pairs from the dataset's retrieval file
    (``pairs_query.txt``) or else from the ground-truth poses; whether they were retrieved."""
    pc = conf["pairs"]
    sfm_pairs = pairs_from_poses.main(
        reference,
        outputs / f"pairs-db-poses{pc['db_num_matched']}.txt",
        pc["db_num_matched"],
        rotation_threshold=pc["rotation_threshold"],
    )
    if (dataset / "pairs_query.txt").exists():
        return sfm_pairs, dataset / "pairs_query.txt", True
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
    return sfm_pairs, loc_pairs, False


def _retrieval_pairs(
    conf: dict,
    reference: pycolmap.Reconstruction,
    images: Path,
    queries: list[str],
    features: Path,
    outputs: Path,
) -> tuple[Path, Path]:
    """Query pairs from a vocabulary tree over the database's features of the retrieval preset
    (``pairs.retrieval_features``, default ``pairs_from_retrieval.TREE_FEATURES``; the run's
    own features when they come from the same extractor): the top ``retrieval_num`` (for
    recall) and the top ``retrieval_num_matched`` (matched)."""
    from . import pairs_from_retrieval

    pc = conf["pairs"]
    tree = pc.get("retrieval_features") or pairs_from_retrieval.TREE_FEATURES
    rconf = resolve_stage_conf(tree, extract_features.confs, "retrieval features")
    if rconf["model"]["name"] != conf["features"]["model"]["name"]:
        extract_features.resolve_weights(rconf, conf["weights_dir"])
        db = sorted(im.name for im in reference.images.values())
        features = extract_features.main(
            rconf,
            images,
            image_list=db + queries,
            feature_path=outputs / f"{rconf['output']}.h5",
            verbose=conf["verbose"],
        )
    n = max(pc["retrieval_num"], pc["retrieval_num_matched"])
    top = pairs_from_retrieval.main(
        features,
        outputs / f"pairs-query-retrieval{n}.txt",
        n,
        query_list=queries,
        db_model=reference,
        index_path=outputs / f"vocab_tree-{features.stem}.bin",
    )
    k = pc["retrieval_num_matched"]
    retrieved = parse_retrieval(top)
    pairs = [(q, r) for q in queries for r in retrieved.get(q, [])[:k]]
    return top, write_pairs(outputs / f"pairs-query-retrieval{n}-top{k}.txt", pairs)


def _consensus(conf: dict, retrieved: bool) -> bool:
    """The localization's pose_consensus: as configured, or (None) on for retrieved pairs."""
    c = conf["localization"]["pose_consensus"]
    return retrieved if c is None else bool(c)


def _query_pairs(
    conf: dict,
    reference: pycolmap.Reconstruction,
    dataset: Path,
    queries: list[str],
    features: Path,
    outputs: Path,
) -> tuple[Path, Path, dict | None, bool]:
    """Database pairs, query pairs (pairs.query: poses or retrieval), for retrieval its
    recall against the pose-based pairs, and whether the query pairs were retrieved."""
    sfm_pairs, loc_pairs, from_file = _pose_pairs(conf, reference, dataset, outputs)
    mode = conf["pairs"]["query"]
    if mode == "poses":  # (or the dataset's own retrieval file)
        return sfm_pairs, loc_pairs, None, from_file
    if mode != "retrieval":
        raise ValueError(f"pairs.query must be 'poses' or 'retrieval', got {mode!r}")
    from .pairs_from_retrieval import retrieval_recall

    images = dataset / "images"
    top, retrieved = _retrieval_pairs(conf, reference, images, queries, features, outputs)
    recall = retrieval_recall(top, loc_pairs)
    logger.info("Retrieval recall against the pose-based pairs: %s", recall)
    return sfm_pairs, retrieved, recall, True


def run(conf: dict | str, dataset: str | Path, outputs: str | Path) -> dict:
    """Run the pipeline on an hloc-layout dataset folder; returns the evaluation summary.

    dataset holds ``images/``, ``sfm_reference/`` (COLMAP model with the reference poses),
    ``queries_with_intrinsics.txt`` and optionally ``gt_poses.txt``.
    """
    conf = resolve(conf)
    check_weights(conf)
    with parallel.maybe_session(ray_kwargs(conf)):
        return _run(conf, Path(dataset), Path(outputs))


def ray_kwargs(conf: dict) -> dict:
    """The workers / ray_address / ray arguments of the stages, from a resolved config."""
    return {"workers": conf["workers"], "ray_address": conf["ray_address"], "ray": conf["ray"]}


def _run(conf: dict, dataset: Path, outputs: Path) -> dict:
    """``run`` on a resolved config (inside the run's Ray session when it has workers)."""
    outputs.mkdir(parents=True, exist_ok=True)
    images = dataset / "images"
    reference = pycolmap.Reconstruction(str(dataset / "sfm_reference"))
    queries_file = dataset / "queries_with_intrinsics.txt"
    queries = [n for n, _ in parse_image_list(queries_file, with_intrinsics=True)]
    names = sorted(im.name for im in reference.images.values()) + queries
    run = stages(conf, images, outputs).prepare(names)
    features = run.features
    sfm_pairs, loc_pairs, retrieval_recall, retrieved = _query_pairs(
        conf, reference, dataset, queries, features, outputs
    )
    sfm_matches = run.match(sfm_pairs, "db")
    with run.stage("triangulate"):
        sfm = triangulation.main(
            outputs / f"sfm_{run.tag}",
            reference,
            images,
            sfm_pairs,
            features,
            sfm_matches,
            max_error=conf["triangulation"]["max_error"],
            verbose=conf["verbose"],
        )
    other = retrieval_recall is not None  # retrieved query pairs: other stores
    qtag = run.tag + ("_retrieval" if other else "")
    loc_matches = run.match(loc_pairs, "retrieval_query" if other else "query", "match_query")
    lc = conf["localization"]
    loc_conf = {"verbose": conf["verbose"], "pose_consensus": _consensus(conf, retrieved)}

    def localize(seed: int, results: Path) -> Path:
        return localize_sfm.main(
            sfm,
            queries_file,
            loc_pairs,
            features,
            loc_matches,
            results,
            ransac_thresh=lc["ransac_thresh"],
            config=dict(loc_conf, ransac_seed=seed),
        )

    seed0 = int(lc.get("ransac_seed", 0))
    with run.stage("localize"):
        results = localize(seed0, outputs / f"results_{qtag}.txt")
    num_states = int(lc.get("ransac_states", 1))
    state_results = [results]
    if num_states > 1:  # the same matches and model: only PnP's RANSAC draw changes
        with run.stage("localize_states"):
            for k in range(1, num_states):
                path = outputs / f"results_{qtag}_ransac{seed0 + k}.txt"
                state_results.append(localize(seed0 + k, path))
    summary: dict[str, Any] = {"name": conf["name"], "results": str(results)}
    summary["timings"] = run.timings
    if retrieval_recall is not None:
        summary["retrieval_recall"] = retrieval_recall
    gt_file = dataset / "gt_poses.txt"
    if gt_file.exists():
        summary.update(evaluate.main(results, gt_file, conf["night_key"]))
        if num_states > 1:
            seeds = list(range(seed0, seed0 + num_states))
            errors = [evaluate.pose_errors(r, gt_file) for r in state_results]
            summary["ransac_states"] = evaluate.summarize_states(errors, seeds, conf["night_key"])
    summary["num_points3D"] = sfm.num_points3D()
    (outputs / f"summary_{qtag}.json").write_text(json.dumps(summary, indent=2, default=str))
    logger.info("Stage times: %s", {k: round(v, 2) for k, v in run.timings.items()})
    return summary


def _photo_root(outputs: Path, images: Path, queries: Path) -> tuple[Path, list[str], list[str]]:
    """outputs/images with links db -> images and query -> queries; db and query names."""
    root = outputs / "images"
    root.mkdir(parents=True, exist_ok=True)
    for link, target in (("db", images), ("query", queries)):
        path = root / link
        if path.is_symlink() and path.resolve() != target.resolve():
            path.unlink()
        if not path.exists():
            path.symlink_to(target.resolve(), target_is_directory=True)
    db = [f"db/{n}" for n in list_images(images)]
    q = [f"query/{n}" for n in list_images(queries)]
    return root, db, q


def query_intrinsics(root: Path, queries: list[str], path: Path) -> Path:
    """queries_with_intrinsics.txt from each query's EXIF, or pycolmap's default guess."""
    cams = [(n, pycolmap.infer_camera_from_image(str(root / n))) for n in queries]
    return write_queries_with_intrinsics(path, cams)


def _write_photo_results(results: Path, outputs: Path) -> dict[str, dict]:
    """OUT/poses.txt (hloc's results format) and OUT/localization.json, names as given."""
    loc = localize_sfm.read_logs(results)["loc"]
    poses = parse_poses(results)
    strip = len("query/")
    write_poses(outputs / "poses.txt", {n[strip:]: p for n, p in poses.items()})
    report = {
        n[strip:]: {
            "success": bool(log["PnP_ret"]["success"]),
            "num_inliers": int(log["PnP_ret"]["num_inliers"]),
            "num_matches": int(log["num_matches"]),
        }
        for n, log in loc.items()
    }
    (outputs / "localization.json").write_text(json.dumps(report, indent=2))
    return report


def run_photos(
    conf: dict | str,
    images: str | Path,
    queries: str | Path,
    outputs: str | Path,
    num_sfm_matched: int = 20,
    num_loc_matched: int = 10,
    exhaustive_below: int = 40,
    verbose: bool = False,
) -> dict[str, dict]:
    """Localize query photos against a day model reconstructed from unposed photos.

    Reconstructs ``images`` (the conf's features, ``reconstruction.run_from_images``'s
    matcher, of exhaustive pairs or of retrieved pairs above ``exhaustive_below`` images),
    retrieves ``num_loc_matched`` database images per query with a vocabulary tree, matches
    them with the conf's matcher (objects detected when it needs them), localizes the queries
    with intrinsics from EXIF (or inferred) and writes OUT/poses.txt, OUT/localization.json
    and OUT/model_with_queries.png. Every stage resumes.
    """
    conf = resolve(conf)
    check_weights(conf)
    verbose = verbose or conf["verbose"]
    with parallel.maybe_session(ray_kwargs(conf)):
        return _run_photos(
            conf,
            images,
            queries,
            outputs,
            num_sfm_matched,
            num_loc_matched,
            exhaustive_below,
            verbose,
        )


def _run_photos(
    conf: dict,
    images: str | Path,
    queries: str | Path,
    outputs: str | Path,
    num_sfm_matched: int,
    num_loc_matched: int,
    exhaustive_below: int,
    verbose: bool,
) -> dict[str, dict]:
    """``run_photos`` on a resolved config (inside the run's Ray session when it has workers)."""
    from . import pairs_from_retrieval, reconstruction
    from .viz_localization import plot_model_with_queries

    images, queries, outputs = Path(images), Path(queries), Path(outputs)
    for d, what in ((images, "images"), (queries, "queries")):
        if not d.is_dir():
            raise FileNotFoundError(f"The {what} folder does not exist: {d}")
    outputs.mkdir(parents=True, exist_ok=True)
    root, db, qs = _photo_root(outputs, images, queries)
    sfm = reconstruction.run_from_images(  # its own matcher: the database is matched alone
        root,
        outputs,
        feature_conf=conf["features"],
        pairs="exhaustive" if len(db) < exhaustive_below else "retrieval",
        num_matched=num_sfm_matched,
        image_list=db,
        verbose=verbose,
    )
    if sfm is None:
        raise ValueError(f"no model could be reconstructed from the photos in {images}")
    run = stages(conf, root, outputs, verbose).prepare(db + qs)
    feats = run.features
    loc_pairs = pairs_from_retrieval.main(
        feats,
        outputs / f"pairs-query-retrieval{num_loc_matched}.txt",
        num_loc_matched,
        query_list=qs,
        db_model=sfm,
        index_path=outputs / "vocab_tree.bin",
    )
    tag = run.tag
    loc_matches = run.match(loc_pairs, "query")
    results = localize_sfm.main(
        sfm,
        query_intrinsics(root, qs, outputs / "queries_with_intrinsics.txt"),
        loc_pairs,
        feats,
        loc_matches,
        outputs / f"results_{tag}.txt",
        ransac_thresh=conf["localization"]["ransac_thresh"],
        # intrinsics from EXIF or a guess: refine the focal length and distortion with the pose
        config={
            "refinement": {"refine_focal_length": True, "refine_extra_params": True},
            "verbose": verbose,
            "pose_consensus": _consensus(conf, retrieved=True),
        },
    )
    report = _write_photo_results(results, outputs)
    fig = plot_model_with_queries(sfm, results, path=outputs / "model_with_queries.png")
    import matplotlib.pyplot as plt

    plt.close(fig)
    ok = sum(r["success"] for r in report.values())
    logger.info("Localized %d / %d query photos: %s", ok, len(report), outputs / "poses.txt")
    return report
