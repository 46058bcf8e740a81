"""Structure-from-motion from unposed images: our features and matches into COLMAP's
incremental mapper (pycolmap 4.2.1), in the shape of hloc's ``reconstruction.main``."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from . import logger
from .triangulation import import_features, import_matches
from .utils.colmap_output import colmap_output
from .utils.io import StoreError, list_images, names_in_store, open_h5
from .utils.weights import add_weights_option

CAMERA_MODES = tuple(pycolmap.CameraMode.__members__)  # AUTO, SINGLE, PER_FOLDER, PER_IMAGE
STATS_FILE = "reconstruction.json"
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
# presets of run_from_images when none is given
DEFAULT_FEATURES, DEFAULT_MATCHER = "sift", "NN-mutual"


def camera_mode_of(mode: str | pycolmap.CameraMode) -> pycolmap.CameraMode:
    """A pycolmap CameraMode from its name (AUTO, SINGLE, PER_FOLDER, PER_IMAGE) or itself."""
    if isinstance(mode, pycolmap.CameraMode):
        return mode
    key = str(mode).upper().replace("-", "_")
    if key not in CAMERA_MODES:
        raise ValueError(f"Unknown camera_mode '{mode}'; choose from {', '.join(CAMERA_MODES)}")
    return pycolmap.CameraMode.__members__[key]


def create_empty_db(database_path: Path) -> None:
    """A fresh COLMAP database (an existing file is replaced)."""
    if database_path.exists():
        database_path.unlink()
    pycolmap.Database.open(str(database_path)).close()


def import_images(
    image_dir: Path,
    database_path: Path,
    camera_mode: str | pycolmap.CameraMode,
    image_list: list[str],
    camera_model: str | None = None,
    verbose: bool = False,
) -> dict[str, int]:
    """Add images and their cameras (EXIF focal, else pycolmap's guess); returns name -> id."""
    options = pycolmap.ImageReaderOptions()
    if camera_model is not None:
        options.camera_model = camera_model
    with colmap_output(verbose):
        pycolmap.import_images(
            str(database_path),
            str(image_dir),
            camera_mode_of(camera_mode),
            image_names=list(image_list),
            options=options,
        )
    return get_image_ids(database_path)


def get_image_ids(database_path: Path) -> dict[str, int]:
    """Image name -> image id of a COLMAP database."""
    db = pycolmap.Database.open(str(database_path))
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def check_image_sizes(database_path: Path, features: Path, image_ids: dict[str, int]) -> None:
    """The features' image_size must be the size COLMAP read from the image file."""
    db = pycolmap.Database.open(str(database_path))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        sizes = {im.name: cams[im.camera_id] for im in db.read_all_images()}
    finally:
        db.close()
    bad = []
    with open_h5(features) as f:
        for name in image_ids:
            if "image_size" not in f[name]:
                continue
            w, h = np.asarray(f[name]["image_size"][()]).astype(int).ravel()[:2]
            cam = sizes[name]
            if (w, h) != (cam.width, cam.height):
                bad.append(f"{name}: features {w}x{h}, image {cam.width}x{cam.height}")
    if bad:
        raise StoreError(
            f"Features in {features} were extracted from images of another size than those "
            f"in the image folder ({len(bad)} images): {bad[:5]}"
        )


def geometric_verification(
    database_path: Path,
    verbose: bool = False,
    max_error: float = 4.0,
    num_threads: int = -1,
    seed: int = 0,
) -> dict[str, int]:
    """COLMAP's two-view verification (E / F / H RANSAC) of every matched pair."""
    tvg_options = pycolmap.TwoViewGeometryOptions()
    tvg_options.ransac.max_error = float(max_error)
    tvg_options.ransac.random_seed = int(seed)
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = int(num_threads)
    with colmap_output(verbose):
        pycolmap.geometric_verification(
            str(database_path),
            verifier_options=verifier,
            two_view_geometry_options=tvg_options,
        )
    db = pycolmap.Database.open(str(database_path))
    try:
        pairs, tvgs = db.read_two_view_geometries()
        verified = [g for g in tvgs if len(g.inlier_matches) > 0]
        return {
            "verified_pairs": len(verified),
            "inliers": int(sum(len(g.inlier_matches) for g in verified)),
        }
    finally:
        db.close()


def model_stats(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    """Registered images, 3D points, observations, track length and reprojection error."""
    num_points = rec.num_points3D()
    return {
        "num_reg_images": rec.num_reg_images(),
        "num_points3D": num_points,
        "num_observations": rec.compute_num_observations(),
        "mean_track_length": rec.compute_mean_track_length() if num_points else 0.0,
        "mean_reprojection_error": rec.compute_mean_reprojection_error() if num_points else 0.0,
        "num_cameras": rec.num_cameras(),
    }


def mapper_options(
    num_threads: int, seed: int, num_images: int, **overrides: Any
) -> pycolmap.IncrementalPipelineOptions:
    """Incremental-mapping options: deterministic seed; small sets keep a small model."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(num_threads)
    opts.random_seed = int(seed)
    opts.min_model_size = min(opts.min_model_size, max(2, num_images // 2))
    for key, value in overrides.items():
        target = opts
        *path, last = key.split(".")
        for p in path:
            target = getattr(target, p)
        if not hasattr(target, last):
            raise KeyError(f"Unknown incremental mapping option '{key}'")
        setattr(target, last, value)
    return opts


def run_reconstruction(
    sfm_dir: Path,
    database_path: Path,
    image_dir: Path,
    options: pycolmap.IncrementalPipelineOptions,
    verbose: bool = False,
) -> pycolmap.Reconstruction | None:
    """Incremental mapping; the largest model (most registered images) is written to sfm_dir."""
    models_path = sfm_dir / "models"
    if models_path.exists():
        shutil.rmtree(models_path)
    models_path.mkdir(parents=True)
    with colmap_output(verbose):
        models = pycolmap.incremental_mapping(
            str(database_path), str(image_dir), str(models_path), options
        )
    if not models:
        logger.error("Could not reconstruct any model from %s", database_path)
        return None
    best = max(models, key=lambda i: models[i].num_reg_images())
    logger.info(
        "Reconstructed %d model(s); the largest, #%d, has %d images",
        len(models),
        best,
        models[best].num_reg_images(),
    )
    for name in MODEL_FILES:
        (sfm_dir / name).unlink(missing_ok=True)
    models[best].write(str(sfm_dir))
    return models[best]


def _fingerprint(
    image_list: list[str], pairs: Path, features: Path, matches: Path, settings: dict
) -> dict[str, Any]:
    digest = hashlib.sha1(pairs.read_bytes()).hexdigest()
    return {
        "images": hashlib.sha1("\n".join(image_list).encode()).hexdigest(),
        "num_images": len(image_list),
        "pairs": digest,
        # file names, not paths: an outputs folder can be moved and still resume
        "features": Path(features).name,
        "matches": Path(matches).name,
        **settings,
    }


def finished_model(sfm_dir: Path, inputs: dict | None = None) -> pycolmap.Reconstruction | None:
    """The model of a finished run in sfm_dir (None if absent); refuses other inputs."""
    stats_path = Path(sfm_dir) / STATS_FILE
    if not stats_path.exists() or not (Path(sfm_dir) / "images.bin").exists():
        return None
    record = json.loads(stats_path.read_text())
    if inputs is not None and record.get("inputs") != inputs:
        old = record.get("inputs") or {}
        diff = sorted(k for k in set(old) | set(inputs) if old.get(k) != inputs.get(k))
        raise RuntimeError(
            f"{sfm_dir} holds a model reconstructed from other inputs (differs in "
            f"{', '.join(diff)}); pass overwrite=True (--overwrite) or use another sfm_dir"
        )
    return pycolmap.Reconstruction(str(sfm_dir))


def main(
    sfm_dir: str | Path,
    image_dir: str | Path,
    pairs: str | Path,
    features: str | Path,
    matches: str | Path,
    camera_mode: str | pycolmap.CameraMode = "AUTO",
    verbose: bool = False,
    skip_geometric_verification: bool = False,
    min_match_score: float | None = None,
    image_list: list[str] | str | Path | None = None,
    camera_model: str | None = None,
    num_threads: int | None = None,
    seed: int = 0,
    mapper_conf: dict | None = None,
    overwrite: bool = False,
) -> pycolmap.Reconstruction | None:
    """Reconstruct unposed images from features + matches; write the largest model to sfm_dir.

    Cameras come from the images' EXIF (or pycolmap's default focal guess), shared per
    ``camera_mode``: AUTO / SINGLE / PER_FOLDER / PER_IMAGE (COLMAP's ImageReader modes).
    Registered images, 3D points and the mean reprojection error are logged and recorded in
    ``sfm_dir/reconstruction.json``; a finished model is reused unless ``overwrite``.
    """
    sfm_dir, image_dir = Path(sfm_dir), Path(image_dir)
    pairs, features, matches = Path(pairs), Path(features), Path(matches)
    for path, what in ((features, "Features"), (pairs, "Pairs"), (matches, "Matches")):
        if not path.exists():
            raise FileNotFoundError(f"{what} file does not exist: {path}")
    names = list_images(image_dir, image_list)
    missing = sorted(set(names) - names_in_store(features))
    if missing:
        raise StoreError(
            f"{len(missing)} of the {len(names)} images have no features in {features}: "
            f"{missing[:10]} (extract them, or restrict image_list)"
        )
    mode = camera_mode_of(camera_mode).name
    settings = {
        "camera_mode": mode,
        "camera_model": camera_model,
        "skip_geometric_verification": skip_geometric_verification,
        "min_match_score": min_match_score,
        "seed": seed,
        "mapper_conf": mapper_conf or {},
    }
    inputs = _fingerprint(names, pairs, features, matches, settings)
    if not overwrite:
        done = finished_model(sfm_dir, inputs)
        if done is not None:
            logger.info("Reusing the finished model in %s: %s", sfm_dir, _describe(done))
            return done
    sfm_dir.mkdir(parents=True, exist_ok=True)
    (sfm_dir / STATS_FILE).unlink(missing_ok=True)
    threads = num_threads if num_threads is not None else min(os.cpu_count() or 1, 16)
    t0 = time.time()
    database = sfm_dir / "database.db"
    image_ids, stats = _build_database(
        database, image_dir, names, features, pairs, matches, settings, threads, verbose
    )
    options = mapper_options(threads, seed, len(image_ids), **(mapper_conf or {}))
    logger.info("Running incremental mapping on %d images...", len(image_ids))
    rec = run_reconstruction(sfm_dir, database, image_dir, options, verbose)
    if rec is None:
        return None
    record = {
        "inputs": inputs,
        "num_input_images": len(image_ids),
        **stats,
        **model_stats(rec),
        "unregistered_images": sorted(
            set(image_ids) - {rec.images[i].name for i in rec.reg_image_ids()}
        ),
        "time_s": round(time.time() - t0, 2),
    }
    (sfm_dir / STATS_FILE).write_text(json.dumps(record, indent=2))
    logger.info("Reconstruction: %s of %d input images", _describe(rec), len(image_ids))
    return rec


def _build_database(
    database: Path,
    image_dir: Path,
    names: list[str],
    features: Path,
    pairs: Path,
    matches: Path,
    settings: dict,
    threads: int,
    verbose: bool,
) -> tuple[dict[str, int], dict[str, Any]]:
    """A COLMAP database of the images, their features and (verified) matches; import stats."""
    create_empty_db(database)
    image_ids = import_images(
        image_dir, database, settings["camera_mode"], names, settings["camera_model"], verbose
    )
    check_image_sizes(database, features, image_ids)
    import_features(image_ids, database, features)
    unverified = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    two_view = (
        (lambda a, b, m: (m, unverified)) if settings["skip_geometric_verification"] else None
    )
    where = "the reconstructed images (check image_list / image_dir)"
    imported = import_matches(
        image_ids, database, pairs, matches, settings["min_match_score"], two_view, where
    )
    stats: dict[str, Any] = {k: imported[k] for k in ("pairs", "matches")}
    if not settings["skip_geometric_verification"]:
        seed = settings["seed"]
        stats.update(geometric_verification(database, verbose, num_threads=threads, seed=seed))
    logger.info(
        "Imported %d images, %d pairs with %d matches%s",
        len(image_ids),
        stats["pairs"],
        stats["matches"],
        f"; {stats['verified_pairs']} pairs verified with {stats['inliers']} inliers"
        if "verified_pairs" in stats
        else "",
    )
    return image_ids, stats


def _describe(rec: pycolmap.Reconstruction) -> str:
    s = model_stats(rec)
    return (
        f"{s['num_reg_images']} registered images, {s['num_points3D']} 3D points, "
        f"mean track length {s['mean_track_length']:.2f}, "
        f"mean reprojection error {s['mean_reprojection_error']:.3f} px"
    )


def read_stats(sfm_dir: str | Path) -> dict[str, Any]:
    """The statistics recorded by a finished reconstruction in sfm_dir."""
    path = Path(sfm_dir) / STATS_FILE
    if not path.exists():
        raise FileNotFoundError(f"No finished reconstruction in {sfm_dir} ({path} is absent)")
    return json.loads(path.read_text())


def run_from_images(
    image_dir: str | Path,
    outputs: str | Path,
    feature_conf: dict | None = None,
    matcher_conf: dict | None = None,
    pairs: str = "exhaustive",
    num_matched: int = 20,
    camera_mode: str = "AUTO",
    image_list: list[str] | str | Path | None = None,
    verbose: bool = False,
    overwrite: bool = False,
) -> pycolmap.Reconstruction | None:
    """Extract, pair (exhaustive or vocabulary-tree retrieval), match, reconstruct into outputs.

    Defaults: the ``DEFAULT_FEATURES`` and ``DEFAULT_MATCHER`` presets; a matcher that reads
    objects is refused (this path has no object stage).
    """
    from . import extract_features, match_features, pairs_from_exhaustive, pairs_from_retrieval
    from .orchestrate import Stages

    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    feature_conf = feature_conf or extract_features.confs[DEFAULT_FEATURES]
    matcher_conf = matcher_conf or match_features.confs[DEFAULT_MATCHER]
    names = list_images(image_dir, image_list)
    run = Stages(feature_conf, matcher_conf, None, image_dir, outputs, verbose, overwrite)
    feats = run.prepare(names).features
    if pairs == "exhaustive":
        sfm_pairs = pairs_from_exhaustive.main(outputs / "pairs-sfm.txt", image_list=names)
    elif pairs == "retrieval":
        sfm_pairs = pairs_from_retrieval.main(
            feats,
            outputs / f"pairs-sfm-retrieval{num_matched}.txt",
            num_matched,
            query_list=names,
            db_list=names,
            index_path=outputs / "vocab_tree.bin",
        )
    else:
        raise ValueError(f"pairs must be 'exhaustive' or 'retrieval', got '{pairs}'")
    return main(
        outputs / "sfm",
        image_dir,
        sfm_pairs,
        feats,
        run.match(sfm_pairs, "sfm"),
        camera_mode=camera_mode,
        image_list=names,
        verbose=verbose,
        overwrite=overwrite,
    )


def cli(argv: list[str] | None = None) -> pycolmap.Reconstruction | None:
    """Command line: ``ogul reconstruct --images DIR --outputs OUT [--conf PRESET]``."""
    from . import extract_features, match_features

    p = argparse.ArgumentParser(prog="ogul reconstruct", description=run_from_images.__doc__)
    p.add_argument("--images", type=Path, required=True, help="folder of (day) photos")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument(
        "--conf",
        default=None,
        help="pipeline preset (sift+ogul, ...) or file whose 'features' are used; default: SIFT",
    )
    p.add_argument("--features", default=None, choices=list(extract_features.confs))
    p.add_argument("--matcher", default=DEFAULT_MATCHER, choices=list(match_features.confs))
    add_weights_option(p)
    p.add_argument("--pairs", default="exhaustive", choices=["exhaustive", "retrieval"])
    p.add_argument("--num-matched", type=int, default=20, help="retrieved pairs per image")
    p.add_argument("--camera-mode", default="AUTO", choices=list(CAMERA_MODES))
    p.add_argument("--image-list", type=Path, default=None)
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    feature_name: str | dict = a.features or DEFAULT_FEATURES
    if a.conf is not None and a.features is None:
        from .config import load_conf

        feature_name = load_conf(a.conf).get("features", DEFAULT_FEATURES)
    if isinstance(feature_name, str):
        if feature_name not in extract_features.confs:
            raise KeyError(f"Unknown features preset '{feature_name}'")
        feature_conf = json.loads(json.dumps(extract_features.confs[feature_name]))
    else:
        feature_conf = feature_name
    extract_features.resolve_weights(feature_conf, a.weights_dir)
    extract_features.check_weights(feature_conf)
    rec = run_from_images(
        a.images,
        a.outputs,
        feature_conf,
        match_features.confs[a.matcher],
        pairs=a.pairs,
        num_matched=a.num_matched,
        camera_mode=a.camera_mode,
        image_list=a.image_list,
        verbose=a.verbose,
        overwrite=a.overwrite,
    )
    if rec is None:  # a user error (photos that do not overlap enough), not a success
        raise ValueError(f"no model could be reconstructed from the photos in {a.images}")
    return rec


if __name__ == "__main__":
    cli()
