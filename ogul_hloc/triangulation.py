"""Triangulate a reference model with known poses from features and matches (pycolmap 4.2.1)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .utils.colmap_output import colmap_output
from .utils.geometry import (
    calibration_matrix,
    fundamental_from_poses,
    max_epipolar_distance,
    relative_pose,
)
from .utils.io import InputError, check_output_path, get_keypoints, get_matches
from .utils.parsers import parse_pairs


def create_db_from_model(reconstruction: pycolmap.Reconstruction, database_path: Path) -> dict:
    """A COLMAP database holding the model's rigs, cameras, frames and images; name -> id."""
    if database_path.exists():
        database_path.unlink()
    db = pycolmap.Database.open(str(database_path))
    for cam in reconstruction.cameras.values():
        db.write_camera(cam, use_camera_id=True)
    for rig in reconstruction.rigs.values():
        db.write_rig(rig, use_rig_id=True)
    for frame in reconstruction.frames.values():
        db.write_frame(frame, use_frame_id=True)
    for image in reconstruction.images.values():
        db.write_image(image, use_image_id=True)
    db.close()
    return {image.name: image_id for image_id, image in reconstruction.images.items()}


def import_features(image_ids: dict, database_path: Path, features: Path) -> None:
    """Write keypoints (converted to COLMAP's +0.5 convention) into the database."""
    db = pycolmap.Database.open(str(database_path))
    for name, image_id in tqdm(image_ids.items(), desc="import features", unit="img"):
        kp = get_keypoints(features, name).astype(np.float32) + 0.5
        db.write_keypoints(image_id, kp)
    db.close()


def import_matches_with_known_poses(
    image_ids: dict,
    database_path: Path,
    pairs_path: Path,
    matches_path: Path,
    features: Path,
    reconstruction: pycolmap.Reconstruction,
    max_error: float = 4.0,
    min_matches: int = 0,
) -> dict:
    """Import raw matches and their known-pose-verified inliers (CALIBRATED two-view geometry)."""
    db = pycolmap.Database.open(str(database_path))
    stats = {"pairs": 0, "matches": 0, "inliers": 0}
    seen = set()
    kp_cache: dict[str, np.ndarray] = {}

    def kps(name):
        if name not in kp_cache:
            kp_cache[name] = get_keypoints(features, name)
        return kp_cache[name]

    for name0, name1 in tqdm(parse_pairs(pairs_path), desc="import matches", unit="pair"):
        if name0 not in image_ids or name1 not in image_ids:
            missing = name0 if name0 not in image_ids else name1
            raise InputError(
                f"{pairs_path}: pair ({name0}, {name1}) names the image '{missing}', which is "
                "not in the reference model"
            )
        id0, id1 = image_ids[name0], image_ids[name1]
        if id0 == id1 or (id0, id1) in seen or (id1, id0) in seen:
            continue
        seen.add((id0, id1))
        matches, _ = get_matches(matches_path, name0, name1)
        im0, im1 = reconstruction.images[id0], reconstruction.images[id1]
        cam0 = reconstruction.cameras[im0.camera_id]
        cam1 = reconstruction.cameras[im1.camera_id]
        R, t = relative_pose(im0.cam_from_world(), im1.cam_from_world())
        F = fundamental_from_poses(calibration_matrix(cam0), calibration_matrix(cam1), R, t)
        if len(matches):
            err = max_epipolar_distance(F, kps(name0)[matches[:, 0]], kps(name1)[matches[:, 1]])
            inliers = matches[err <= max_error]
        else:
            inliers = matches
        db.write_matches(id0, id1, matches.astype(np.uint32))
        config = (
            pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            if len(inliers) >= max(min_matches, 1)
            else pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        )
        tvg = pycolmap.TwoViewGeometry(inlier_matches=inliers.astype(np.uint32), config=config)
        db.write_two_view_geometry(id0, id1, tvg)
        stats["pairs"] += 1
        stats["matches"] += len(matches)
        stats["inliers"] += len(inliers)
    db.close()
    return stats


def main(
    sfm_dir: str | Path,
    reference_model: str | Path | pycolmap.Reconstruction,
    image_dir: str | Path,
    pairs: str | Path,
    features: str | Path,
    matches: str | Path,
    skip_geometric_verification: bool = False,
    max_error: float = 4.0,
    min_track_length: int = 2,
    verbose: bool = False,
) -> pycolmap.Reconstruction:
    """Triangulate 3D points of a reference model (poses fixed) and write it to sfm_dir.

    COLMAP's own log lines are shown only when ``verbose``.
    """
    sfm_dir = Path(sfm_dir)
    inputs = {"--images": image_dir, "--pairs": pairs, "--features": features, "--matches": matches}
    if not isinstance(reference_model, pycolmap.Reconstruction):
        inputs["--reference"] = reference_model
    check_output_path(sfm_dir, inputs)
    for label in ("--pairs", "--features", "--matches"):
        if not Path(inputs[label]).exists():
            raise FileNotFoundError(f"{label} does not exist: {inputs[label]}")
    sfm_dir.mkdir(parents=True, exist_ok=True)
    if isinstance(reference_model, pycolmap.Reconstruction):
        reference = reference_model
    else:
        if not Path(reference_model).exists():
            raise FileNotFoundError(f"Reference model does not exist: {reference_model}")
        reference = pycolmap.Reconstruction(str(reference_model))
    database = sfm_dir / "database.db"
    image_ids = create_db_from_model(reference, database)
    import_features(image_ids, database, Path(features))
    stats = import_matches_with_known_poses(
        image_ids,
        database,
        Path(pairs),
        Path(matches),
        Path(features),
        reference,
        max_error=1e9 if skip_geometric_verification else max_error,
    )
    logger.info(
        "Imported %d pairs: %d matches, %d verified with the known poses",
        stats["pairs"],
        stats["matches"],
        stats["inliers"],
    )
    reference = pycolmap.Reconstruction(reference)
    reference.delete_all_points2D_and_points3D()
    options = pycolmap.IncrementalPipelineOptions()
    options.triangulation.min_angle = 1.0
    tmp = sfm_dir / "_triangulation_tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    with colmap_output(verbose):
        rec = pycolmap.triangulate_points(
            reference, str(database), str(image_dir), str(tmp), options=options
        )
    shutil.rmtree(tmp, ignore_errors=True)
    if min_track_length > 2:
        for pid in list(rec.point3D_ids()):
            if rec.points3D[pid].track.length() < min_track_length:
                rec.delete_point3D(pid)
    rec.write(str(sfm_dir))
    logger.info("Triangulated model: %s", rec.summary().replace("\n", " "))
    return rec


def cli(argv: list[str] | None = None) -> pycolmap.Reconstruction:
    """Command line of the triangulation stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--sfm-dir", type=Path, required=True)
    p.add_argument("--reference", type=Path, required=True)
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--pairs", type=Path, required=True)
    p.add_argument("--features", type=Path, required=True)
    p.add_argument("--matches", type=Path, required=True)
    p.add_argument("--max-error", type=float, default=4.0)
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    args = p.parse_args(argv)
    return main(
        args.sfm_dir,
        args.reference,
        args.images,
        args.pairs,
        args.features,
        args.matches,
        max_error=args.max_error,
        verbose=args.verbose,
    )
