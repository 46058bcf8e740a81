"""Tests of the urban geometry layer on renders with exact ground truth and on real facades."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from ogul_hloc.geometry import (
    align_boxes,
    analyze_image,
    boxes_to_quads,
    detect_line_segments,
    estimate_vanishing_points,
    plot_geometry,
    quad_iou,
    quads_to_boxes,
    rectification_residuals,
    rectify_planes,
    segment_planes,
)
from ogul_hloc.synth import generate_city, tiny_conf
from ogul_hloc.synth.corner import render_corner

VIEWS = [  # (yaw, pitch, roll, focal) of the corner renders; both faces visible
    (45.0, -8.0, 0.0, 500.0),
    (32.0, 6.0, 2.0, 600.0),
    (55.0, -14.0, -2.0, 450.0),
]


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@pytest.fixture
def logs():
    """Messages logged by ogul_hloc (its logger does not propagate to the root)."""
    from ogul_hloc import logger

    h = _Records()
    logger.addHandler(h)
    yield h
    logger.removeHandler(h)


def vp_angle(a: np.ndarray, b: np.ndarray, K: np.ndarray) -> float:
    """Angle (deg) between the 3-D directions of two homogeneous VPs."""
    da, db = np.linalg.solve(K, a), np.linalg.solve(K, b)
    c = abs(da @ db) / np.linalg.norm(da) / np.linalg.norm(db)
    return float(np.degrees(np.arccos(min(1.0, c))))


@pytest.fixture(scope="module")
def renders():
    return [
        render_corner(yaw=y, pitch=p, roll=r, focal=f, seed=i)
        for i, (y, p, r, f) in enumerate(VIEWS)
    ]


@pytest.fixture(scope="module")
def geoms(renders):
    return [analyze_image(r.image, K=r.K) for r in renders]


def test_line_segments(renders):
    img = renders[0].image
    seg = detect_line_segments(img)
    assert seg.ndim == 2 and seg.shape[1] == 5 and len(seg) > 50
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    assert length.min() >= 20.0
    assert np.all((seg[:, 4] >= 0) & (seg[:, 4] <= 1))
    more = detect_line_segments(img, min_length=8.0)
    assert len(more) > len(seg)
    # colour input gives the same segments as grey
    colour = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    assert len(detect_line_segments(colour)) == len(seg)


@pytest.mark.parametrize("use_k", [True, False])
def test_vanishing_points_exact_renders(renders, use_k):
    for r in renders:
        seg = detect_line_segments(r.image)
        vp = estimate_vanishing_points(seg, r.image.shape[::-1], K=r.K if use_k else None)
        vert = vp.vps[vp.kinds == 0]
        hor = vp.vps[vp.kinds == 1]
        assert len(vert) == 1
        assert vp_angle(vert[0], r.vp_vertical, r.K) < 2.0
        for gt in r.vp_horizontal:  # both facades' horizontal VPs are found
            assert min(vp_angle(h, gt, r.K) for h in hor) < 1.0
        assert vp.segment_labels.shape == (len(seg),)
        assert np.all(np.abs(np.linalg.norm(vp.vps, axis=1) - 1) < 1e-9)


def test_vanishing_points_deterministic(renders):
    seg = detect_line_segments(renders[1].image)
    a = estimate_vanishing_points(seg, (640, 480), conf={"seed": 3})
    b = estimate_vanishing_points(seg, (640, 480), conf={"seed": 3})
    np.testing.assert_array_equal(a.vps, b.vps)
    np.testing.assert_array_equal(a.segment_labels, b.segment_labels)


def test_quad_iou_against_opencv():
    rng = np.random.default_rng(0)

    def random_convex(n):  # cyclic quads are convex
        ang = np.sort(rng.uniform(0, 2 * np.pi, (n, 4)), 1)
        return rng.uniform(0, 100, (n, 1, 2)) + rng.uniform(10, 40, (n, 1, 1)) * np.stack(
            [np.cos(ang), np.sin(ang)], -1
        )

    a, b = random_convex(25), random_convex(30)
    ref = np.zeros((25, 30))
    for i in range(25):
        for j in range(30):
            pa, pb = a[i].astype(np.float32), b[j].astype(np.float32)
            inter, _ = cv2.intersectConvexConvex(pa, pb)
            ref[i, j] = inter / (cv2.contourArea(pa) + cv2.contourArea(pb) - inter)
    iou = quad_iou(a, b)
    assert iou.shape == (25, 30) and (ref > 0.05).sum() > 10
    np.testing.assert_allclose(iou, ref, atol=1e-4)
    sq = boxes_to_quads(np.array([[0, 0, 10, 10]]))
    assert quad_iou(sq, sq)[0, 0] == pytest.approx(1.0)
    assert quad_iou(sq, sq + [5, 0])[0, 0] == pytest.approx(1 / 3)
    assert quad_iou(sq, sq[:, ::-1] + [0, 5])[0, 0] == pytest.approx(1 / 3)  # orientation-free
    assert quad_iou(sq, sq + [20, 0])[0, 0] == 0.0
    assert quad_iou(np.zeros((0, 4, 2)), sq).shape == (0, 1)
    # shared edge, containment, degenerate quads
    assert quad_iou(sq, sq + [10, 0])[0, 0] == pytest.approx(0.0, abs=1e-9)
    inner = boxes_to_quads(np.array([[2, 2, 7, 7]]))
    assert quad_iou(sq, inner)[0, 0] == pytest.approx(0.25)
    z = np.zeros((2, 4, 2))
    iz = quad_iou(z, np.concatenate([z, sq]))
    assert np.all(np.isfinite(iz)) and np.all(iz == 0)


def test_align_boxes_improves_iou(renders, geoms):
    for r, g in zip(renders, geoms):
        boxes = quads_to_boxes(r.windows)  # axis-aligned boxes enclosing the GT windows
        quads, vp_ids, ok = align_boxes(boxes, g)
        assert quads.shape == (len(boxes), 4, 2) and quads.dtype == np.float32
        assert ok.mean() > 0.9
        before = np.diag(quad_iou(boxes_to_quads(boxes), r.windows))
        after = np.diag(quad_iou(quads, r.windows))
        assert after.mean() > before.mean() + 0.05
        assert after.mean() > 0.9
        # each window's horizontal VP is the one of its own facade
        hor = g.vps.vps[vp_ids[ok, 1]]
        gt = r.vp_horizontal[r.window_face[ok]]
        err = np.array([vp_angle(h, t, r.K) for h, t in zip(hor, gt)])
        assert np.mean(err < 2.0) > 0.9


def test_align_boxes_without_vps_passes_through(logs):
    blank = analyze_image(np.full((120, 160), 128, np.uint8))
    boxes = np.array([[10, 10, 50, 40], [60, 20, 90, 80]], np.float32)
    quads, vp_ids, ok = align_boxes(boxes, blank)
    np.testing.assert_array_equal(quads, boxes_to_quads(boxes))
    assert not ok.any() and np.all(vp_ids == -1)
    assert any("passed through" in m for m in logs.messages)
    q, v, o = align_boxes(np.zeros((0, 4)), blank)
    assert q.shape == (0, 4, 2) and v.shape == (0, 2) and o.shape == (0,)


def test_plane_segmentation_columns(renders, geoms):
    for r, g in zip(renders, geoms):
        cols = segment_planes(g, g.image_size)
        assert cols.shape == (r.image.shape[1],)
        hor = g.vps.horizontal
        # map each estimated horizontal VP to its GT facade
        face_of = {
            int(h): int(np.argmin([vp_angle(g.vps.vps[h], t, r.K) for t in r.vp_horizontal]))
            for h in hor
        }
        pred = np.array([face_of.get(int(c), -1) for c in cols])
        gt = r.column_gt
        acc = np.mean(pred[gt >= 0] == gt[gt >= 0])
        assert acc > 0.9, acc


def test_rectify_planes_synthetic(renders, geoms):
    r, g = renders[0], geoms[0]
    planes = rectify_planes(r.image, g, max_size=700)
    assert len(planes) == 2
    for p in planes:
        assert max(p.image.shape[:2]) <= 701
        res = rectification_residuals(p, g)
        assert len(res) > 20
        assert np.median(res) < 1.0 and np.percentile(res, 90) < 2.5
        # GT windows of this facade become axis-aligned; their boxes map back to the quads
        face = int(np.argmin([vp_angle(g.vps.vps[p.vp_ids[1]], t, r.K) for t in r.vp_horizontal]))
        win = r.windows[r.window_face == face]
        c = win.mean(1)
        win = win[(c[:, 0] >= p.columns[0]) & (c[:, 0] <= p.columns[1])]
        rect = p.points_to_rectified(win.astype(np.float64))
        back = p.boxes_to_original(quads_to_boxes(rect))
        iou = np.diag(quad_iou(back, win))
        assert len(win) > 5 and np.median(iou) > 0.9


def test_degenerate_inputs(logs):
    rng = np.random.default_rng(0)
    stripes = np.zeros((200, 300), np.uint8)
    stripes[:, ::20] = 255  # one line direction only
    radial = np.zeros((300, 300), np.uint8)  # lines through the image centre
    for a in np.linspace(0, np.pi, 12, endpoint=False):
        d = 140 * np.array([np.cos(a), np.sin(a)])
        cv2.line(radial, tuple((150 + d).astype(int)), tuple((150 - d).astype(int)), 255, 2)
    cases = {
        "blank": np.zeros((240, 320), np.uint8),
        "noise": rng.integers(0, 255, (120, 160)).astype(np.uint8),
        "stripes": stripes,
        "radial": radial,
        "tiny": np.zeros((3, 3), np.uint8),
        "tiny_colour": np.full((12, 9, 3), 80, np.uint8),
        "float": np.zeros((50, 60), np.float32),
    }
    for name, img in cases.items():
        n0 = len(logs.messages)
        g = analyze_image(img)
        assert not g.ok, name
        assert len(logs.messages) > n0, name  # a log line says why
        assert g.columns.shape == (img.shape[1],)
        planes = rectify_planes(img, g)
        assert planes == [], name
        q, _, ok = align_boxes(np.array([[1, 1, 2, 2]]), g)
        assert q.shape == (1, 4, 2) and not ok.any()
    assert any("no vertical+horizontal" in m for m in logs.messages)
    with pytest.raises(ValueError, match="invalid image"):
        analyze_image(np.zeros((0, 5), np.uint8))
    vp = estimate_vanishing_points(np.zeros((0, 5)), (10, 10))
    assert len(vp) == 0


@pytest.mark.shared
def test_real_facade_rectification(tmp_path, shared):
    path = shared("data", "evd", "1", "grand.png")
    img = cv2.imread(str(path))
    g = analyze_image(img)
    assert g.ok
    planes = rectify_planes(img, g, max_size=800)
    assert planes
    res = np.concatenate([rectification_residuals(p, g) for p in planes])
    assert len(res) > 100
    assert np.median(res) < 1.0, np.median(res)
    out = tmp_path / "grand.png"
    plot_geometry(img, g, out, planes=planes)
    assert out.exists() and out.stat().st_size > 10000


def test_segment_pixel_convention():
    img = np.zeros((100, 120), np.uint8)
    img[:, 50:] = 200  # step edge between pixel centres 49 and 50: x = 49.5 (hloc)
    img_h = np.zeros((100, 120), np.uint8)
    img_h[40:] = 200
    seg = detect_line_segments(img)
    seg_h = detect_line_segments(img_h)
    assert len(seg) == 1 and len(seg_h) == 1
    assert abs(seg[0, 0] - 49.5) < 0.05 and abs(seg[0, 2] - 49.5) < 0.05
    assert abs(seg_h[0, 1] - 39.5) < 0.05 and abs(seg_h[0, 3] - 39.5) < 0.05


def test_rolled_camera_uses_intrinsics():
    # 50 deg roll: image orientation alone cannot tell vertical from horizontal; K can
    r = render_corner(roll=50.0)
    g = analyze_image(r.image, K=r.K)
    assert g.ok
    assert vp_angle(g.vps.vps[g.vertical_vp], r.vp_vertical, r.K) < 2.0
    hor = g.vps.vps[g.vps.horizontal]
    for gt in r.vp_horizontal:
        assert min(vp_angle(h, gt, r.K) for h in hor) < 1.0


@pytest.fixture(scope="module")
def tiny_city(tmp_path_factory):
    from ogul_hloc.benchmarks.geometry import city_items

    out = tmp_path_factory.mktemp("city")
    generate_city(out, tiny_conf)

    return [it for it in city_items(out) if it["kind"] != "query_night"]


def test_synthetic_city_day_images(tiny_city):
    v_err, h_hit, before, after = [], [], [], []
    for it in tiny_city:
        g = analyze_image(it["image"], K=it["K"])
        vert = g.vps.vps[g.vps.kinds == 0]
        v_err.append(min([vp_angle(v, it["vertical"], it["K"]) for v in vert] or [np.inf]))
        hor = g.vps.vps[g.vps.horizontal]
        if len(it["horizontal"]):
            best = (
                min(vp_angle(h, t, it["K"]) for h in hor for t in it["horizontal"])
                if len(hor)
                else np.inf
            )
            h_hit.append(best < 2.0)
        if len(it["windows"]):
            boxes = quads_to_boxes(it["windows"])
            before.append(np.diag(quad_iou(boxes_to_quads(boxes), it["windows"])))
            after.append(np.diag(quad_iou(align_boxes(boxes, g)[0], it["windows"])))
    v_err = np.asarray(v_err)
    assert np.mean(v_err < 2.0) >= 0.75 and np.median(v_err) < 1.0
    assert np.mean(h_hit) >= 0.5
    before, after = np.concatenate(before), np.concatenate(after)
    assert len(before) > 20 and after.mean() > before.mean() + 0.03


def test_polygon_area_known_values_and_degenerate_polygons():
    """Shoelace areas: signed by orientation, any vertex count, zero without a vertex."""
    from ogul_hloc.geometry.quads import polygon_area

    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], np.float64)
    assert polygon_area(square) == pytest.approx(4.0)
    assert polygon_area(square[::-1]) == pytest.approx(-4.0)
    assert polygon_area(np.array([[0, 0], [4, 0], [0, 3]], np.float64)) == pytest.approx(6.0)
    hexagon = np.c_[np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)]
    assert polygon_area(hexagon) == pytest.approx(1.5 * np.sqrt(3))
    assert polygon_area(np.array([[1.0, 2.0]])) == 0.0
    assert polygon_area(np.zeros((0, 2))) == 0.0
    assert polygon_area(np.zeros((3, 0, 2))).tolist() == [0.0, 0.0, 0.0]
    batch = polygon_area(np.stack([square, square * 3]))
    assert batch == pytest.approx([4.0, 36.0])
