"""Triangulate a reference model with known poses from features and matches (pycolmap 4.2.1)."""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Callable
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
from .utils.io import InputError, StoreError, check_output_path, get_keypoints, get_matches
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


TwoView = Callable[
    [str, str, np.ndarray], "tuple[np.ndarray, pycolmap.TwoViewGeometryConfiguration]"
]


def import_matches(
    image_ids: dict[str, int],
    database_path: Path,
    pairs_path: Path,
    matches_path: Path,
    min_match_score: float | None = None,
    two_view: TwoView | None = None,
    where: str = "the database",
) -> dict[str, int]:
    """Write the raw matches of every pair (once, either order) into the database.

    ``two_view(name0, name1, matches)`` gives a pair's inlier matches and the configuration of
    the two-view geometry written beside them (None: none is written, COLMAP verifies later).
    A pair naming an image outside ``image_ids`` (``where``: what they are) is an InputError;
    matches that index keypoints beyond the imported ones are a StoreError.
    """
    db = pycolmap.Database.open(str(database_path))
    stats = {"pairs": 0, "matches": 0, "inliers": 0}
    seen: set[tuple[int, int]] = set()
    try:
        for name0, name1 in tqdm(parse_pairs(pairs_path), desc="import matches", unit="pair"):
            missing = next((n for n in (name0, name1) if n not in image_ids), None)
            if missing is not None:
                raise InputError(
                    f"{pairs_path}: pair ({name0}, {name1}) names the image '{missing}', which "
                    f"is not in {where}"
                )
            id0, id1 = image_ids[name0], image_ids[name1]
            if id0 == id1 or (id0, id1) in seen or (id1, id0) in seen:
                continue
            seen.add((id0, id1))
            matches, scores = get_matches(matches_path, name0, name1)
            if min_match_score is not None:
                matches = matches[scores > min_match_score]
            n0, n1 = db.num_keypoints_for_image(id0), db.num_keypoints_for_image(id1)
            if len(matches) and (matches[:, 0].max() >= n0 or matches[:, 1].max() >= n1):
                raise StoreError(
                    f"Matches of ({name0}, {name1}) in {matches_path} index keypoints beyond "
                    f"the {n0} / {n1} keypoints of the features: features and matches disagree"
                )
            matches = matches.astype(np.uint32)
            db.write_matches(id0, id1, matches)
            if two_view is not None:
                inliers, config = two_view(name0, name1, matches)
                inliers = inliers.astype(np.uint32)
                tvg = pycolmap.TwoViewGeometry(inlier_matches=inliers, config=config)
                db.write_two_view_geometry(id0, id1, tvg)
                stats["inliers"] += len(inliers)
            stats["pairs"] += 1
            stats["matches"] += len(matches)
    finally:
        db.close()
    return stats


def known_pose_verifier(
    reconstruction: pycolmap.Reconstruction,
    image_ids: dict[str, int],
    features: Path,
    max_error: float = 4.0,
    min_matches: int = 0,
) -> TwoView:
    """A pair's matches within max_error px of the epipolar lines of the known poses
    (CALIBRATED; DEGENERATE below min_matches, or none)."""
    kp_cache: dict[str, np.ndarray] = {}

    def kps(name: str) -> np.ndarray:
        if name not in kp_cache:
            kp_cache[name] = get_keypoints(features, name)
        return kp_cache[name]

    def verify(
        name0: str, name1: str, matches: np.ndarray
    ) -> tuple[np.ndarray, pycolmap.TwoViewGeometryConfiguration]:
        im0 = reconstruction.images[image_ids[name0]]
        im1 = reconstruction.images[image_ids[name1]]
        cam0 = reconstruction.cameras[im0.camera_id]
        cam1 = reconstruction.cameras[im1.camera_id]
        R, t = relative_pose(im0.cam_from_world(), im1.cam_from_world())
        F = fundamental_from_poses(calibration_matrix(cam0), calibration_matrix(cam1), R, t)
        inliers = matches
        if len(matches):
            m = matches.astype(np.int64)
            err = max_epipolar_distance(F, kps(name0)[m[:, 0]], kps(name1)[m[:, 1]])
            inliers = matches[err <= max_error]
        config = (
            pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            if len(inliers) >= max(min_matches, 1)
            else pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        )
        return inliers, config

    return verify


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
    max_error = 1e9 if skip_geometric_verification else max_error
    verify = known_pose_verifier(reference, image_ids, Path(features), max_error)
    stats = import_matches(
        image_ids,
        database,
        Path(pairs),
        Path(matches),
        two_view=verify,
        where="the reference model",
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
