"""Pose consensus over retrieved images, on generated 2D-3D correspondences with a known pose."""

from __future__ import annotations

import numpy as np
import pycolmap

from ogul_hloc.localize_sfm import QueryLocalizer
from ogul_hloc.utils.geometry import rotation_translation_error

W, H = 640, 480


def _camera() -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[500.0, 500.0, W / 2, H / 2])


def _pose(yaw_deg: float, t: tuple[float, float, float]) -> pycolmap.Rigid3d:
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return pycolmap.Rigid3d(pycolmap.Rotation3d(rot), np.asarray(t, float))


def _seen_points(rng, pose: pycolmap.Rigid3d, n: int, cam) -> tuple[np.ndarray, np.ndarray]:
    """n world points 8-20 m in front of ``pose``, and their pixels (COLMAP convention)."""
    uv = rng.uniform([20, 20], [W - 20, H - 20], (n, 2))
    depth = rng.uniform(8, 20, n)
    rays = np.c_[(uv - [W / 2, H / 2]) / cam.params[0], np.ones(n)] * depth[:, None]
    m = np.asarray(pose.matrix())
    world = (rays - m[:, 3]) @ m[:, :3]  # cam_from_world inverted
    return world, np.asarray(cam.img_from_cam(rays))


def _scene(
    num_right: tuple[int, ...],
    num_wrong: tuple[int, ...],
    seed: int = 0,
    wrong_focal: float = 500.0,
):
    """Correspondences of one query from database images that see the right place (each
    consistent with the true pose) and of look-alikes (each coherent with its own wrong
    pose, seen with focal length ``wrong_focal``). Returns the camera, keypoints, query
    indices, 3D points, database index and the true pose."""
    rng = np.random.default_rng(seed)
    cam = _camera()
    other = pycolmap.Camera(
        model="PINHOLE", width=W, height=H, params=[wrong_focal, wrong_focal, W / 2, H / 2]
    )
    truth = _pose(10.0, (0.5, 0.0, 1.0))
    kps, xyz, db = [], [], []
    wrong = [_pose(10.0 + 60 * (i + 1), (8.0 * (i + 1), 0.0, -3.0)) for i in range(9)]
    groups = [(n, truth, cam) for n in num_right]
    groups += [(n, wrong[i], other) for i, n in enumerate(num_wrong)]
    for j, (n, pose, seen_by) in enumerate(groups):
        world, uv = _seen_points(rng, pose, n, seen_by)
        kps.append(uv - 0.5 + rng.normal(0, 0.5, uv.shape))  # ours: COLMAP's minus 0.5
        xyz.append(world)
        db.append(np.full(n, j))
    kpq = np.concatenate(kps)
    return cam, kpq, np.arange(len(kpq)), np.concatenate(xyz), np.concatenate(db), truth


def _error(pose: pycolmap.Rigid3d, truth: pycolmap.Rigid3d) -> tuple[float, float]:
    """Camera centre distance (m) and rotation angle (degrees) between two poses."""
    R, t = pose.rotation.matrix(), pose.translation
    return rotation_translation_error(R, t, truth.rotation.matrix(), truth.translation)


def test_consensus_keeps_the_pose_several_images_agree_on():
    """One look-alike image with more correspondences than the two right images together:
    the pooled PnP follows it, the consensus keeps the pose both right images support."""
    cam, kpq, q_idx, xyz, db, truth = _scene(num_right=(25, 20), num_wrong=(70,))
    loc = QueryLocalizer(pycolmap.Reconstruction())
    pooled = loc.estimate(cam, kpq, q_idx, xyz)
    assert _error(pooled["cam_from_world"], truth)[0] > 5.0  # the look-alike wins the vote
    ret = loc.estimate_consensus(cam, kpq, q_idx, xyz, db, 3)
    t, r = _error(ret["cam_from_world"], truth)
    assert t < 0.1 and r < 0.5, (t, r)
    assert ret["consensus"]["support"] == 2 and ret["consensus"]["candidate"] in (0, 1)
    mask = np.asarray(ret["inlier_mask"], bool)
    assert mask.shape == (len(q_idx),) and int(mask.sum()) == ret["num_inliers"]
    assert mask[db < 2].mean() > 0.95 and mask[db == 2].mean() < 0.05


def test_consensus_agrees_with_pooled_pnp_when_every_image_is_right():
    cam, kpq, q_idx, xyz, db, truth = _scene(num_right=(30, 20, 15), num_wrong=())
    loc = QueryLocalizer(pycolmap.Reconstruction())
    pooled = loc.estimate(cam, kpq, q_idx, xyz)
    ret = loc.estimate_consensus(cam, kpq, q_idx, xyz, db, 3)
    assert ret["consensus"]["support"] == 3
    assert _error(ret["cam_from_world"], truth)[0] < 0.1
    assert _error(ret["cam_from_world"], pooled["cam_from_world"])[0] < 0.05
    assert ret["num_inliers"] >= 0.95 * len(q_idx)


def test_consensus_with_too_few_correspondences_gives_no_pose():
    """Two correspondences in all: no PnP and no pose, as the pooled PnP."""
    cam, kpq, q_idx, xyz, db, _ = _scene(num_right=(2,), num_wrong=())
    loc = QueryLocalizer(pycolmap.Reconstruction())
    assert loc.estimate(cam, kpq, q_idx, xyz) is None
    assert loc.estimate_consensus(cam, kpq, q_idx, xyz, db, 1) is None


def test_consensus_scores_each_candidate_with_the_intrinsics_it_refined():
    """With the focal length refined (photos without EXIF), every PnP refines the camera it
    is given: each candidate is scored with its own intrinsics, and the caller's camera ends
    with those of the returned pose. A look-alike seen with another focal length comes last,
    so scoring every candidate with the camera as the last PnP left it would lose the pose
    the right images agree on."""
    cam, kpq, q_idx, xyz, db, truth = _scene((30, 25, 20), (40,), seed=2, wrong_focal=900.0)
    guess = pycolmap.Camera(model="SIMPLE_PINHOLE", width=W, height=H, params=[420.0, W / 2, H / 2])
    loc = QueryLocalizer(pycolmap.Reconstruction(), {"refinement": {"refine_focal_length": True}})
    ret = loc.estimate_consensus(guess, kpq, q_idx, xyz, db, 4)
    assert ret["consensus"]["support"] == 3, ret["consensus"]
    t, r = _error(ret["cam_from_world"], truth)
    assert t < 0.2 and r < 0.5, (t, r)
    assert abs(guess.params[0] - 500.0) < 5.0, guess.params


def test_ransac_seed_is_a_conf_key_and_seed_0_is_the_default_draw():
    """Two equal consensus sets (20 right, 20 look-alike correspondences): which pose PnP's
    RANSAC keeps depends on its draw. Seed 0 (the default) is reproduced exactly, and other
    seeds find the other pose."""
    cam, kpq, q_idx, xyz, _, truth = _scene(num_right=(20,), num_wrong=(20,))

    def pose(conf):
        ret = QueryLocalizer(pycolmap.Reconstruction(), conf).estimate(cam, kpq, q_idx, xyz)
        return np.asarray(ret["cam_from_world"].matrix())

    default = pose(None)
    np.testing.assert_array_equal(pose({"ransac_seed": 0}), default)
    np.testing.assert_array_equal(pose(None), default)  # one draw per seed
    errors = [_error(pycolmap.Rigid3d(pose({"ransac_seed": s})), truth)[0] for s in range(8)]
    assert min(errors) < 0.1 and max(errors) > 5.0, errors  # both poses among the seeds
