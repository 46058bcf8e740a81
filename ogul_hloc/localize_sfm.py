"""Localize query images against a triangulated reference model (2D-3D matches + PnP).

The logs (``RESULTS_logs.pkl``) follow hloc's ``localize_sfm`` layout, so hloc's
``visualization.visualize_loc`` and our ``viz_localization.plot_localized_query`` read them.
"""

from __future__ import annotations

import argparse
import copy
import pickle
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .utils.colmap_output import colmap_output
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
        self.conf = {"ransac": {"max_error": 12.0}, "min_inliers": 6, "ransac_seed": 0}
        self.conf.update(conf or {})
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

    def correspondences(
        self,
        qname: str,
        db_names: list[str],
        features: str | Path,
        matches: str | Path,
        features_ref: str | Path | None = None,
        return_db: bool = False,
    ) -> tuple[np.ndarray, ...]:
        """2D keypoint indices of the query, 3D point ids and positions matched to them.

        With ``return_db`` also, per correspondence, the index in db_names of the database
        image it comes from and that image's keypoint index.
        """
        kpq = get_keypoints(features, qname)
        q_idx, p_ids, p_xyz, db_idx, db_kp = [], [], [], [], []
        for i, db_name in enumerate(db_names):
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
            db_idx.append(np.full(int(valid.sum()), i, np.int64))
            db_kp.append(m[valid, 1])
        if not q_idx:
            out = (kpq, np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)))
            return (*out, np.zeros(0, int), np.zeros(0, int)) if return_db else out
        out = (kpq, np.concatenate(q_idx), np.concatenate(p_ids), np.concatenate(p_xyz))
        if return_db:
            return (*out, np.concatenate(db_idx), np.concatenate(db_kp))
        return out

    def estimate(
        self, camera: pycolmap.Camera, kpq: np.ndarray, q_idx: np.ndarray, pts3d: np.ndarray
    ) -> dict | None:
        """pycolmap's PnP (LO-RANSAC + refinement) on the correspondences; None if it fails."""
        if len(q_idx) < 3:
            return None
        # a query keypoint may match several 3D points (hloc keeps all; duplicates are fine)
        pts2d = kpq[q_idx] + 0.5
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = float(self.conf["ransac"]["max_error"])
        est.ransac.random_seed = int(self.conf["ransac_seed"])  # 0: the table's one draw
        # e.g. {"refine_focal_length": True, "refine_extra_params": True} for photos whose
        # intrinsics are only a guess (no EXIF focal), as in hloc's demo
        ref = pycolmap.AbsolutePoseRefinementOptions()
        for key, value in self.conf.get("refinement", {}).items():
            setattr(ref, key, value)
        with colmap_output(self.conf.get("verbose", False)):
            return pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)

    def inliers_of(
        self,
        pose: pycolmap.Rigid3d,
        camera: pycolmap.Camera,
        kpq: np.ndarray,
        q_idx: np.ndarray,
        pts3d: np.ndarray,
    ) -> np.ndarray:
        """Which correspondences ``pose`` reprojects within the RANSAC threshold (in front)."""
        x = pts3d @ pose.rotation.matrix().T + pose.translation
        front = x[:, 2] > 1e-6
        err = np.full(len(x), np.inf)
        if front.any():
            uv = np.asarray(camera.img_from_cam(x[front]))
            err[front] = np.linalg.norm(uv - (kpq[q_idx[front]] + 0.5), axis=1)
        return err < float(self.conf["ransac"]["max_error"])

    def estimate_consensus(
        self,
        camera: pycolmap.Camera,
        kpq: np.ndarray,
        q_idx: np.ndarray,
        pts3d: np.ndarray,
        db_idx: np.ndarray,
        num_db: int,
    ) -> dict | None:
        """PnP whose pose most retrieved images agree on; None if every PnP fails.

        Candidates: the pose of all correspondences pooled (hloc's) and the pose of each
        database image's correspondences alone. A candidate's support is the number of
        database images with at least ``min_inliers`` correspondences it reprojects within
        the threshold (ties: more inliers). The correspondences of the images that support
        the best candidate are then estimated and refined together. Retrieved images of a
        look-alike facade each give a coherent wrong pose that only that image supports,
        while the images of the right place agree.
        The answer's ``inlier_mask`` indexes all correspondences; ``consensus`` holds the
        support and the candidate (-1: pooled, else the database index).
        """
        need = int(self.conf["min_inliers"])

        def pnp(  # on a copy: a refinement of the intrinsics changes the camera in place
            sel: slice | np.ndarray,
        ) -> dict | None:
            cam = copy.deepcopy(camera)
            ret = self.estimate(cam, kpq, q_idx[sel], pts3d[sel])
            return None if ret is None else dict(ret, camera=cam)

        pooled = pnp(slice(None))
        cands = [(-1, pooled)] if pooled is not None else []
        counts = np.bincount(db_idx, minlength=num_db)
        for j in np.nonzero(counts >= need)[0]:
            ret = pnp(db_idx == j)
            if ret is not None and ret["num_inliers"] >= need:
                cands.append((int(j), ret))
        best = None
        for j, ret in cands:
            inl = self.inliers_of(ret["cam_from_world"], ret["camera"], kpq, q_idx, pts3d)
            per_db = np.bincount(db_idx[inl], minlength=num_db)
            score = (int((per_db >= need).sum()), int(inl.sum()))
            if best is None or score > best[0]:
                best = (score, j, ret, per_db)
        if best is None:
            return None
        (support, _), j, ret, per_db = best
        # the images that agree, localized together (as hloc localizes a covisible cluster)
        sub = np.nonzero(np.isin(db_idx, np.nonzero(per_db >= need)[0]))[0]
        final = pnp(sub) if len(sub) >= need else None
        mask = np.zeros(len(q_idx), bool)
        if final is not None and final["num_inliers"] >= need:
            mask[sub[np.asarray(final["inlier_mask"], bool).reshape(-1)]] = True
        else:  # keep the candidate; its mask indexes its own correspondences
            final = ret
            own = np.arange(len(q_idx)) if j < 0 else np.nonzero(db_idx == j)[0]
            mask[own[np.asarray(ret["inlier_mask"], bool).reshape(-1)]] = True
        camera.params = final.pop("camera").params  # as estimate: the camera it refined
        final = dict(final, inlier_mask=mask, num_inliers=int(mask.sum()))
        final["consensus"] = {"support": support, "candidate": j, "num_candidates": len(cands)}
        return final

    def localize(
        self,
        camera: pycolmap.Camera,
        kpq: np.ndarray,
        q_idx: np.ndarray,
        p_ids: np.ndarray,
        pts3d: np.ndarray,
    ) -> dict | None:
        """PnP on the gathered 2D-3D correspondences; None below ``min_inliers``."""
        if len(q_idx) < self.conf["min_inliers"]:
            return None
        ret = self.estimate(camera, kpq, q_idx, pts3d)
        if ret is None or ret["num_inliers"] < self.conf["min_inliers"]:
            return None
        ret["points2D_idx"] = q_idx
        ret["points3D_ids"] = p_ids
        return ret


def query_log(
    db_ids: list[int],
    kpq: np.ndarray,
    q_idx: np.ndarray,
    p_ids: np.ndarray,
    db_idx: np.ndarray,
    db_kp: np.ndarray,
    ret: dict | None,
    success: bool,
    pose: pycolmap.Rigid3d,
    camera: pycolmap.Camera,
    consensus: bool = False,
) -> dict:
    """One query's log in hloc's layout (its ``localize_sfm.pose_from_cluster``) plus ours.

    hloc's ``visualization.visualize_loc`` reads ``PnP_ret['inlier_mask']``,
    ``keypoints_query`` (COLMAP coordinates: ours + 0.5), ``db`` (model image ids) and
    ``keypoint_index_to_db`` = (query keypoint of each correspondence, [(3D point id,
    [index into db, ...]), ...]); one entry per correspondence, in PnP input order.
    ``PnP_ret`` holds pycolmap's answer (``cam_from_world``, ``num_inliers``,
    ``inlier_mask``) also when the query failed (then ``success`` is False,
    ``cam_from_world`` is the pose written to the results and the mask is that of the
    rejected estimate, all False without one).
    """
    n = len(q_idx)
    mask = np.zeros(n, bool)
    num_inliers = 0
    if ret is not None:
        mask = np.asarray(ret["inlier_mask"], bool).reshape(-1)
        num_inliers = int(ret["num_inliers"])
    pnp = {k: v for k, v in (ret or {}).items() if k not in ("points2D_idx", "points3D_ids")}
    pnp.update(
        success=bool(success),
        cam_from_world=pose,
        num_inliers=num_inliers,
        inlier_mask=mask,
        camera=camera,
    )
    ids = [int(i) for i in p_ids]
    return {
        "db": [int(i) for i in db_ids],
        "PnP_ret": pnp,
        "keypoints_query": np.asarray(kpq, np.float64)[q_idx] + 0.5,
        "points3D_ids": ids,
        "points3D_xyz": None,  # as hloc: the positions are in the model
        "num_matches": int(n),
        "keypoint_index_to_db": (
            [int(i) for i in q_idx],
            [(pid, [int(d)]) for pid, d in zip(ids, db_idx)],
        ),
        "covisibility_clustering": False,
        "pose_consensus": bool(consensus),  # ours: PnP_ret["consensus"] says how it chose
        # ours: the summary kept from before, and each correspondence's database keypoint
        "success": bool(success),
        "num_inliers": num_inliers if success else 0,
        "keypoints_db_index": np.asarray(db_kp, np.int64),
    }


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
    """Localize each query of a queries-with-intrinsics file; write 'name q t' results.

    ``RESULTS_logs.pkl`` holds hloc's logs: top-level ``features``, ``matches``,
    ``retrieval`` (paths) and ``loc`` = {query: ``query_log(...)``}. ``config``:
    ``min_inliers``, ``refinement`` (pycolmap options), ``verbose``, ``ransac_seed`` (PnP's
    RANSAC random seed, default 0) and ``pose_consensus``
    (keep the pose most retrieved images agree on, ``QueryLocalizer.estimate_consensus``;
    off: one PnP on all correspondences pooled, as hloc without covisibility clustering).
    """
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
    consensus = bool(conf.get("pose_consensus", False))
    logs: dict = {
        "features": Path(features),
        "matches": Path(matches),
        "retrieval": Path(retrieval),
        "loc": {},
    }
    poses = {}
    failed = 0
    for qname, camera in tqdm(queries_list, desc="localize", unit="query"):
        db_names = retrieval_dict.get(qname, [])
        kpq, q_idx, p_ids, p_xyz, db_idx, db_kp = localizer.correspondences(
            qname, db_names, features, matches, return_db=True
        )
        # as localizer.localize, keeping the rejected estimate's inliers for the logs
        if consensus:
            raw = localizer.estimate_consensus(camera, kpq, q_idx, p_xyz, db_idx, len(db_names))
        else:
            raw = localizer.estimate(camera, kpq, q_idx, p_xyz)
        need = localizer.conf["min_inliers"]
        success = raw is not None and len(q_idx) >= need and raw["num_inliers"] >= need
        if success:
            pose = raw["cam_from_world"]
        else:
            failed += 1
            # hloc writes the pose of the best database image when PnP fails
            if db_names:
                pose = rec.images[localizer.name_to_id[db_names[0]]].cam_from_world()
            else:
                pose = pycolmap.Rigid3d()
        poses[qname] = rigid_to_qt(pose)
        db_ids = [localizer.name_to_id[n] for n in db_names]
        logs["loc"][qname] = query_log(
            db_ids, kpq, q_idx, p_ids, db_idx, db_kp, raw, success, pose, camera, consensus
        )
    results = Path(results)
    write_poses(results, poses)
    with open(f"{results}_logs.pkl", "wb") as f:
        pickle.dump(logs, f)
    logger.info("Localized %d/%d queries; results in %s", len(poses) - failed, len(poses), results)
    return results


def read_logs(results: str | Path) -> dict:
    """The logs written next to a results file (``RESULTS_logs.pkl``)."""
    path = Path(f"{results}_logs.pkl")
    if not path.exists():
        raise FileNotFoundError(f"Localization logs do not exist: {path}")
    with open(path, "rb") as f:
        return pickle.load(f)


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
    p.add_argument(
        "--pose-consensus",
        action="store_true",
        help="keep the pose most retrieved images agree on (for retrieved pairs)",
    )
    p.add_argument("--ransac-seed", type=int, default=0, help="PnP's RANSAC random seed")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log lines")
    args = p.parse_args(argv)
    return main(
        args.reference_sfm,
        args.queries,
        args.retrieval,
        args.features,
        args.matches,
        args.results,
        args.ransac_thresh,
        config={
            "verbose": args.verbose,
            "pose_consensus": args.pose_consensus,
            "ransac_seed": args.ransac_seed,
        },
    )
