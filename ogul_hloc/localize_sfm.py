"""Localize query images against a triangulated reference model (2D-3D matches + PnP)."""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .utils.io import StoreError, check_output_path, get_keypoints, get_matches
from .utils.parsers import parse_image_list, parse_retrieval, rigid_to_qt, write_poses


def point3d_ids_of_image(image: pycolmap.Image) -> np.ndarray:
    """Per-keypoint 3D point id of a reference image (-1 where untriangulated)."""
    ids = np.full(image.num_points2D(), -1, dtype=np.int64)
    idx = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
    if len(idx):
        ids[idx] = [image.points2D[int(i)].point3D_id for i in idx]
    return ids


class QueryLocalizer:
    """Gathers 2D-3D correspondences of a query and runs pycolmap's PnP."""

    def __init__(self, reconstruction: pycolmap.Reconstruction, conf: dict | None = None):
        self.rec = reconstruction
        self.conf = {"ransac": {"max_error": 12.0}, "min_inliers": 6, **(conf or {})}
        self._p3d: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.name_to_id = {im.name: iid for iid, im in reconstruction.images.items()}

    def p3d(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Cached per-keypoint 3D ids (-1 none) and 3D positions (NaN none) of a reference image."""
        if image_id not in self._p3d:
            ids = point3d_ids_of_image(self.rec.images[image_id])
            xyz = np.full((len(ids), 3), np.nan)
            has = np.nonzero(ids >= 0)[0]
            if len(has):
                xyz[has] = [self.rec.points3D[int(i)].xyz for i in ids[has]]
            self._p3d[image_id] = (ids, xyz)
        return self._p3d[image_id]

    def correspondences(self, qname, db_names, features, matches, features_ref=None):
        """2D keypoint indices of the query, 3D point ids and positions matched to them."""
        kpq = get_keypoints(features, qname)
        q_idx, p_ids, p_xyz = [], [], []
        for db_name in db_names:
            if db_name not in self.name_to_id:
                raise KeyError(f"Retrieved image '{db_name}' is not in the reference model")
            db_id = self.name_to_id[db_name]
            ids, xyz = self.p3d(db_id)
            m, _ = get_matches(matches, qname, db_name)
            if len(m) == 0:
                continue
            if m[:, 1].max() >= len(ids):
                raise StoreError(
                    f"Matches of ({qname}, {db_name}) index keypoint {m[:, 1].max()} but the "
                    f"reference image has {len(ids)} keypoints: features and model disagree"
                )
            pid = ids[m[:, 1]]
            valid = pid >= 0
            q_idx.append(m[valid, 0])
            p_ids.append(pid[valid])
            p_xyz.append(xyz[m[valid, 1]])
        if not q_idx:
            return kpq, np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3))
        return kpq, np.concatenate(q_idx), np.concatenate(p_ids), np.concatenate(p_xyz)

    def localize(self, camera, kpq, q_idx, p_ids, pts3d) -> dict | None:
        """PnP (LO-RANSAC + refinement) on the gathered 2D-3D correspondences."""
        if len(q_idx) < self.conf["min_inliers"]:
            return None
        # a query keypoint may match several 3D points (hloc keeps all; duplicates are fine)
        pts2d = kpq[q_idx] + 0.5
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = float(self.conf["ransac"]["max_error"])
        est.ransac.random_seed = 0
        ret = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est)
        if ret is None or ret["num_inliers"] < self.conf["min_inliers"]:
            return None
        ret["points2D_idx"] = q_idx
        ret["points3D_ids"] = p_ids
        return ret


def main(
    reference_sfm: str | Path | pycolmap.Reconstruction,
    queries: str | Path,
    retrieval: str | Path,
    features: str | Path,
    matches: str | Path,
    results: str | Path,
    ransac_thresh: float = 12.0,
    features_ref: str | Path | None = None,
    config: dict | None = None,
) -> Path:
    """Localize each query of a queries-with-intrinsics file; write 'name q t' results."""
    inputs = {"--queries": queries, "--retrieval": retrieval, "--features": features}
    inputs.update({"--matches": matches, "--features-ref": features_ref})
    if not isinstance(reference_sfm, pycolmap.Reconstruction):
        inputs["--reference-sfm"] = reference_sfm
        if not Path(reference_sfm).is_dir():
            raise FileNotFoundError(f"Reference model does not exist: {reference_sfm}")
    check_output_path(results, inputs)
    rec = (
        reference_sfm
        if isinstance(reference_sfm, pycolmap.Reconstruction)
        else pycolmap.Reconstruction(str(reference_sfm))
    )
    queries_list = parse_image_list(queries, with_intrinsics=True)
    retrieval_dict = parse_retrieval(retrieval)
    conf = {"ransac": {"max_error": ransac_thresh}, **(config or {})}
    localizer = QueryLocalizer(rec, conf)
    poses, logs = {}, {"loc": {}, "retrieval": retrieval_dict}
    failed = 0
    for qname, camera in tqdm(queries_list, desc="localize", unit="query"):
        db_names = retrieval_dict.get(qname, [])
        kpq, q_idx, p_ids, p_xyz = localizer.correspondences(qname, db_names, features, matches)
        ret = localizer.localize(camera, kpq, q_idx, p_ids, p_xyz)
        if ret is None:
            failed += 1
            # hloc writes the pose of the best database image when PnP fails
            if db_names:
                pose = rec.images[localizer.name_to_id[db_names[0]]].cam_from_world()
            else:
                pose = pycolmap.Rigid3d()
            poses[qname] = rigid_to_qt(pose)
            logs["loc"][qname] = {"success": False, "num_matches": int(len(q_idx))}
        else:
            poses[qname] = rigid_to_qt(ret["cam_from_world"])
            logs["loc"][qname] = {
                "success": True,
                "num_matches": int(len(q_idx)),
                "num_inliers": int(ret["num_inliers"]),
            }
    results = Path(results)
    write_poses(results, poses)
    with open(f"{results}_logs.pkl", "wb") as f:
        pickle.dump(logs, f)
    logger.info("Localized %d/%d queries; results in %s", len(poses) - failed, len(poses), results)
    return results


def cli(argv: list[str] | None = None) -> Path:
    """Command line of the localization stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--reference-sfm", type=Path, required=True)
    p.add_argument("--queries", type=Path, required=True)
    p.add_argument("--retrieval", type=Path, required=True, help="query-database pairs file")
    p.add_argument("--features", type=Path, required=True)
    p.add_argument("--matches", type=Path, required=True)
    p.add_argument("--results", type=Path, required=True)
    p.add_argument("--ransac-thresh", type=float, default=12.0)
    args = p.parse_args(argv)
    return main(
        args.reference_sfm,
        args.queries,
        args.retrieval,
        args.features,
        args.matches,
        args.results,
        args.ransac_thresh,
    )
