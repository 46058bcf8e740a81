"""Tests of the synthetic day/night city generator and its ground truth."""

import json

import cv2
import numpy as np
import pycolmap
import pytest

from ogul_hloc.synth import City, generate_city, tiny_conf
from ogul_hloc.synth.city import build_scene, render_image

MICRO = {
    **tiny_conf,
    "num_db": 2,
    "num_queries_day": 1,
    "num_queries_night": 1,
    "width": 160,
    "height": 120,
    "segment_lengths": [20.0, 10.0],
    "tpm": 20.0,
}


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    cv2.setNumThreads(1)
    root = tmp_path_factory.mktemp("city")
    generate_city(root, tiny_conf)
    return City.load(root)


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
    root = tmp_path_factory.mktemp("micro")
    generate_city(root, MICRO)
    return City.load(root)


def _sift(img):
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kp, desc = cv2.SIFT_create(nfeatures=1500).detectAndCompute(gray, None)
    return np.array([k.pt for k in kp], float).reshape(-1, 2), desc


def _read_lines(path):
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip()]


def test_layout_and_text_files(city):
    root = city.root
    assert len(city.names_db) == tiny_conf["num_db"]
    n_q = tiny_conf["num_queries_day"] + tiny_conf["num_queries_night"]
    assert len(city.names_query) == n_q
    for name in city.names:
        img = cv2.imread(str(root / "images" / name))
        assert img is not None and img.shape == (tiny_conf["height"], tiny_conf["width"], 3)
        gt = np.load(root / "gt" / (name.replace("/", "-") + ".npz"))
        assert gt["depth"].dtype == np.float32 and gt["plane_id"].dtype == np.int16
    intr = _read_lines(root / "queries_with_intrinsics.txt")
    assert [r[0] for r in intr] == city.names_query
    for r in intr:
        assert r[1] == "PINHOLE" and int(r[2]) == tiny_conf["width"]
        assert np.allclose([float(x) for x in r[4:8]], city.camera(r[0]).params)
    poses = _read_lines(root / "gt_poses.txt")
    assert [r[0] for r in poses] == city.names_query
    for r in poses:
        p = city.pose(r[0])
        q = p.rotation.quat  # xyzw
        assert np.allclose([float(x) for x in r[1:5]], [q[3], q[0], q[1], q[2]])
        assert np.allclose([float(x) for x in r[5:8]], p.translation)
    vps = json.loads((root / "gt" / "vps.json").read_text())
    wins = json.loads((root / "gt" / "windows.json").read_text())
    assert set(vps) == set(city.names) and set(wins) == set(city.names)


def test_determinism(micro, tmp_path):
    a = micro.root
    b = generate_city(tmp_path / "b", MICRO)
    c = generate_city(tmp_path / "c", {**MICRO, "seed": 1})
    names = sorted(p.relative_to(a) for p in (a / "images").rglob("*.png"))
    assert len(names) == 4
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    assert any((a / n).read_bytes() != (c / n).read_bytes() for n in names)
    for f in ("gt/windows.json", "gt/vps.json", "gt_poses.txt", "queries_with_intrinsics.txt"):
        assert (a / f).read_text() == (b / f).read_text(), f


def test_reference_model_matches_scene(city):
    rec = pycolmap.Reconstruction(str(city.root / "sfm_reference"))
    assert len(rec.points3D) == 0
    assert sorted(im.name for im in rec.images.values()) == city.names_db
    for im in rec.images.values():
        meta = city.images[im.name]
        cam = rec.cameras[im.camera_id]
        assert cam.model == pycolmap.CameraModelId.PINHOLE
        assert np.allclose(cam.params, meta["camera"]["params"])
        assert (cam.width, cam.height) == (meta["camera"]["width"], meta["camera"]["height"])
        pose = im.cam_from_world()
        assert np.allclose(pose.matrix(), city.pose(im.name).matrix(), atol=1e-9)
        # the camera centre stored in scene.json is -R^T t
        assert np.allclose(pose.inverse().translation, meta["center"], atol=1e-6)


def test_pixel_convention(city):
    # pycolmap projects to COLMAP coordinates; our projection is hloc (0.5 less)
    name = city.names_db[0]
    X = city.backproject(name, np.array([[100.0, 80.0]]))[0]
    assert np.isfinite(X).all()
    cam = city.camera(name)
    Xc = city.pose(name) * X[0]
    xy_colmap = cam.img_from_cam(Xc[None])[0]
    xy_hloc, _ = city.project(name, X)
    assert np.allclose(xy_colmap - 0.5, xy_hloc[0], atol=1e-6)
    assert np.allclose(xy_hloc[0], [100.0, 80.0], atol=1e-6)


def test_queries_are_perturbed_db_poses(city):
    for q in city.names_query:
        ref = city.images[q]["ref_db"]
        assert ref in city.names_db
        c_q = np.asarray(city.images[q]["center"])
        c_r = np.asarray(city.images[ref]["center"])
        # horizontal offset 0.5-3 m (may shrink when clamped to the street), small height change
        assert np.linalg.norm(c_q - c_r) < 3.0 + 0.5
        angle = np.degrees(pycolmap.Rotation3d(city.Rt(q)[0] @ city.Rt(ref)[0].T).angle())
        assert 0.5 < angle < 20.5
    day = {city.images[q]["ref_db"] + str(city.images[q]["center"]) for q in city.names_query}
    assert len(day) == len(city.names_query)  # all query poses distinct


def test_window_quads_are_projected_corners(city):
    total = 0
    for name in city.names:
        quads, meta = city.windows(name), city.window_meta(name)
        assert quads.shape == (len(meta), 4, 2)
        pid = city.plane_id(name)
        h, w = pid.shape
        hits = []
        for q, m in zip(quads, meta):
            corners = np.asarray(city.windows_3d[m["id"]]["corners"])
            xy, z = city.project(name, corners)
            assert (z > 0).all()
            assert np.allclose(xy, q, atol=1e-3)
            # TL, TR, BR, BL: top edge above the bottom edge, left of right (small roll only)
            assert q[0, 1] < q[3, 1] and q[1, 1] < q[2, 1]
            assert q[0, 0] < q[1, 0] and q[3, 0] < q[2, 0]
            c = np.round(q.mean(0)).astype(int)
            if 0 <= c[0] < w and 0 <= c[1] < h:
                hits.append(pid[c[1], c[0]] == m["plane"])
            assert m["visible_fraction"] >= tiny_conf["window_min_visible"]
        total += len(quads)
        if hits:
            assert np.mean(hits) > 0.8
    assert total > 10


def test_depth_is_analytic_plane_depth(city):
    rng = np.random.default_rng(0)
    n_checked = 0
    for name in city.names:
        depth, pid = city.depth(name), city.plane_id(name)
        sid = city.surface_id(name)
        assert np.isinf(depth[sid < 0]).all() and np.isfinite(depth[sid >= 0]).all()
        assert (pid[pid >= 0] == sid[pid >= 0]).all()
        ys, xs = np.nonzero(pid >= 0)
        if len(xs) == 0:
            continue
        k = rng.choice(len(xs), size=min(200, len(xs)), replace=False)
        xs, ys = xs[k], ys[k]
        R, t = city.Rt(name)
        K = city.K(name)
        for x, y in zip(xs, ys):
            p = city.planes[pid[y, x]]
            ray = np.linalg.solve(K, [x, y, 1.0])
            n_c = R @ p.normal
            z = (p.normal @ p.origin + n_c @ t) / (n_c @ ray)
            assert abs(z - depth[y, x]) < 1e-5 * z
        # backprojected points lie on their plane, inside its bounds, and reproject exactly
        xy = np.stack([xs, ys], 1).astype(float) + rng.uniform(-0.3, 0.3, (len(xs), 2))
        X, valid = city.backproject(name, xy)
        assert valid.all()
        xy2, _ = city.project(name, X)
        assert np.allclose(xy2, xy, atol=1e-6)
        n_checked += len(xs)
    assert n_checked > 500


def _line_point_dist(p, q, vp):
    """Pixel distance from the line through p, q to the (possibly far) vanishing point."""
    line = np.cross(np.r_[p, 1.0], np.r_[q, 1.0])
    line /= np.linalg.norm(line[:2])
    vp = np.asarray(vp) / np.linalg.norm(vp)
    # angle between the segment direction and the direction to the VP, in radians
    mid = (p + q) / 2
    to_vp = vp[:2] - mid * vp[2]
    d = q - p
    cosang = abs(d @ to_vp) / (np.linalg.norm(d) * np.linalg.norm(to_vp) + 1e-12)
    return np.arccos(np.clip(cosang, -1, 1))


def test_vanishing_points_agree_with_window_edges(city):
    n = 0
    for name in city.names:
        vps = city.vps(name)
        vert = np.asarray(vps["vertical"])
        assert abs(np.linalg.norm(vert) - 1) < 1e-9
        R, _ = city.Rt(name)
        v = city.K(name) @ R @ np.array([0, 0, 1.0])
        assert abs(abs(v @ vert) / np.linalg.norm(v) - 1) < 1e-9
        pmap = city.plane_id(name)
        assert set(vps["plane_ids"]) == set(np.unique(pmap[pmap >= 0]).tolist())
        plane_to_vp = {pid: k for k, ids in enumerate(vps["horizontal_plane_ids"]) for pid in ids}
        assert set(plane_to_vp) <= set(vps["plane_ids"])
        for q, m in zip(city.windows(name), city.window_meta(name)):
            q = q.astype(float)
            # vertical edges (TL-BL, TR-BR) point at the vertical VP
            assert _line_point_dist(q[0], q[3], vert) < 1e-3
            assert _line_point_dist(q[1], q[2], vert) < 1e-3
            if m["plane"] in plane_to_vp:
                hvp = vps["horizontal"][plane_to_vp[m["plane"]]]
                assert _line_point_dist(q[0], q[1], hvp) < 1e-3
                assert _line_point_dist(q[3], q[2], hvp) < 1e-3
                n += 1
    assert n > 5


def test_gt_matches_on_sift(city):
    checked = 0
    for q in city.names_query:
        if city.images[q]["kind"] != "query_day":
            continue
        ref = city.images[q]["ref_db"]
        kp0, d0 = _sift(city.image(ref))
        kp1, d1 = _sift(city.image(q))
        m = city.gt_matches(ref, q, kp0, kp1, thresh=2.0)
        if len(m) < 20:
            continue
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
        X, valid = city.backproject(ref, kp0[m[:, 0]])
        assert valid.all()
        xy, z = city.project(q, X)
        assert (z > 0).all()
        assert (np.linalg.norm(xy - kp1[m[:, 1]], axis=1) <= 2.0 + 1e-9).all()
        # consistent with the relative pose: distance to the epipolar line below thresh
        R, t = city.relative_pose(ref, q)
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(city.K(q)).T @ tx @ R @ np.linalg.inv(city.K(ref))
        x0 = np.c_[kp0[m[:, 0]], np.ones(len(m))]
        x1 = np.c_[kp1[m[:, 1]], np.ones(len(m))]
        lines = x0 @ F.T
        epi = np.abs(np.sum(lines * x1, 1)) / np.linalg.norm(lines[:, :2], axis=1)
        assert epi.max() <= 2.0 + 1e-6
        # rendering is geometrically consistent: most descriptor matches by day are correct
        nn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        good = np.array([[a.queryIdx, a.trainIdx] for a, b in nn if a.distance < 0.8 * b.distance])
        Xn, vn = city.backproject(ref, kp0[good[:, 0]])
        xyn, _ = city.project(q, Xn)
        ok = vn & (np.linalg.norm(xyn - kp1[good[:, 1]], axis=1) < 4.0)
        assert ok.mean() > 0.5
        checked += 1
    assert checked >= 1
    # degenerate input
    e = city.gt_matches(city.names_db[0], city.names_db[1], np.zeros((0, 2)), np.zeros((5, 2)))
    assert e.shape == (0, 2)
    with pytest.raises(KeyError):
        city.gt_matches("nope.png", city.names_db[0], np.zeros((1, 2)), np.zeros((1, 2)))


def test_gt_matches_occlusion(city):
    # every pixel of a db image matched against itself: all surface pixels survive, sky not
    name = city.names_db[0]
    h, w = city.depth(name).shape
    ys, xs = np.mgrid[0:h:7, 0:w:7]
    kp = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    m = city.gt_matches(name, name, kp, kp, thresh=0.5)
    surface = city.surface_id(name)[kp[:, 1].astype(int), kp[:, 0].astype(int)] >= 0
    assert (m[:, 0] == m[:, 1]).all()
    assert set(m[:, 0]) == set(np.nonzero(surface)[0])
    # points of view 0 hidden behind a nearer surface in view 1 are rejected
    best = None
    for other in city.names:
        if other == name:
            continue
        X, valid = city.backproject(name, kp)
        xy, z = city.project(other, np.where(valid[:, None], X, 0))
        ix, iy = np.round(xy[:, 0]), np.round(xy[:, 1])
        inb = valid & (z > 0) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        d = np.full(len(kp), np.inf)
        d[inb] = city.depth(other)[iy[inb].astype(int), ix[inb].astype(int)]
        hidden = inb & (z > 1.1 * d)
        if best is None or hidden.sum() > best[0]:
            best = (hidden.sum(), other, xy, inb, hidden)
    n_hidden, other, xy, inb, hidden = best
    assert n_hidden > 0
    # offer the exact reprojections as keypoints of view 1: only the unoccluded ones match
    m2 = city.gt_matches(name, other, kp, np.where(inb[:, None], xy, -1e6), thresh=0.5)
    matched = np.zeros(len(kp), bool)
    matched[m2[:, 0]] = True
    assert not (matched & hidden).any()
    assert matched[inb & ~hidden].mean() > 0.95


def test_night_vs_day(city):
    day = [city.image(n).mean() for n in city.names if city.images[n]["kind"] != "query_night"]
    night_names = [n for n in city.names if city.images[n]["kind"] == "query_night"]
    assert len(night_names) == tiny_conf["num_queries_night"]
    n_windows = len(city.windows_3d)
    lit_sets = []
    for n in night_names:
        img = city.image(n)
        assert img.mean() < 0.4 * np.mean(day)
        lit = set(city.images[n]["lit_windows"])
        assert tiny_conf["lit_fraction"][0] - 0.1 < len(lit) / n_windows
        assert len(lit) / n_windows < tiny_conf["lit_fraction"][1] + 0.1
        lit_sets.append(lit)
        # visible lit windows are bright, visible unlit ones are dark
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        vals_lit, vals_dark = [], []
        for q, m in zip(city.windows(n), city.window_meta(n)):
            mask = np.zeros_like(gray)
            cv2.fillConvexPoly(mask, np.round(q).astype(np.int32), 1)
            if mask.sum() < 20:
                continue
            assert m["lit"] == (m["id"] in lit)
            (vals_lit if m["lit"] else vals_dark).append(gray[mask > 0].mean())
        if vals_lit and vals_dark:
            assert np.median(vals_lit) > 3 * np.median(vals_dark) + 20
        if vals_lit:
            assert np.median(vals_lit) > 4 * gray.mean()
    assert lit_sets[0] != lit_sets[1]  # a different lit subset per night image


def test_day_twin_of_night_query_differs(micro):
    city = micro
    conf = city.conf
    scene = build_scene(conf)
    name = next(n for n in city.names if city.images[n]["kind"] == "query_night")
    meta = city.images[name]
    R, t = city.Rt(name)
    K = city.K(name)
    night, depth, sid, lit, _ = render_image(scene, conf, K, R, t, "query_night", meta["index"])
    assert np.array_equal(night, city.image(name))  # re-rendering reproduces the stored image
    assert np.array_equal(depth, city.depth(name))
    assert sorted(lit.tolist()) == sorted(meta["lit_windows"])
    day, depth_d, *_ = render_image(scene, conf, K, R, t, "query_night", meta["index"], night=False)
    assert np.array_equal(depth_d, depth)  # same geometry
    diff = np.abs(day.astype(float) - night.astype(float)).mean()
    assert diff > 40
    assert day.mean() > 2.5 * night.mean()
