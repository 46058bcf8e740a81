"""Tests of the box descriptors, the object-store stage and the import of external detections."""

from __future__ import annotations

import json
import types
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from ogul_hloc import detect_objects as dobj
from ogul_hloc.detection import descriptors as dd
from ogul_hloc.detection import external
from ogul_hloc.detection.viz import plot_objects
from ogul_hloc.geometry.quads import boxes_to_quads, quad_iou, quads_to_boxes
from ogul_hloc.synth import generate_city, tiny_conf
from ogul_hloc.synth.corner import render_corner
from ogul_hloc.utils import io

torch.set_num_threads(1)
cv2.setNumThreads(1)


# --------------------------------------------------------------------------------------------
# Generated data with known ground truth
# --------------------------------------------------------------------------------------------


def facade_image(seed: int, w: int = 320, h: int = 240) -> tuple[np.ndarray, np.ndarray]:
    """Dark wall with bright axis-aligned windows; returns (RGB image, GT boxes xyxy)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 60, np.uint8)
    img += rng.integers(0, 10, img.shape, dtype=np.uint8)
    boxes = []
    for r in range(2):
        for c in range(3):
            x0 = 30 + c * 95 + int(rng.integers(0, 6))
            y0 = 30 + r * 100 + int(rng.integers(0, 6))
            x1, y1 = x0 + 50, y0 + 60
            img[y0 : y1 + 1, x0 : x1 + 1] = 230
            boxes.append([x0, y0, x1, y1])
    return img, np.array(boxes, np.float32)


def textured_windows(seed: int = 0, w: int = 480, h: int = 360):
    """A facade whose windows each carry a distinct pattern; returns (image, GT quads)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 90, np.uint8)
    quads = []
    yy, xx = np.mgrid[0:70, 0:60].astype(np.float32)
    for r in range(2):
        for c in range(4):
            x0, y0 = 40 + c * 105, 50 + r * 140
            angle = rng.uniform(0, np.pi)
            freq = rng.uniform(0.15, 0.6)
            pattern = np.sin(freq * (np.cos(angle) * xx + np.sin(angle) * yy)) > rng.uniform(
                -0.5, 0.5
            )
            colour = rng.integers(40, 255, 3)
            patch = np.where(pattern[..., None], colour, 255 - colour).astype(np.uint8)
            img[y0 : y0 + 70, x0 : x0 + 60] = patch
            quads.append([[x0, y0], [x0 + 59, y0], [x0 + 59, y0 + 69], [x0, y0 + 69]])
    return img, np.array(quads, np.float32)


def fake_detector_module() -> types.SimpleNamespace:
    """A stand-in detector: bright connected components are windows."""

    def detect(image, detector, scales=(1.0, 2.0)):
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        n, _, stats, _ = cv2.connectedComponentsWithStats((gray > 200).astype(np.uint8), 8)
        st = stats[1:]
        st = st[st[:, 4] >= 30]
        x0, y0 = st[:, 0].astype(np.float32), st[:, 1].astype(np.float32)
        boxes = np.stack([x0, y0, x0 + st[:, 2] - 1, y0 + st[:, 3] - 1], 1)
        return boxes.reshape(-1, 4), np.full(len(boxes), 0.9, np.float32)

    return types.SimpleNamespace(get_detector=lambda name: {"name": name}, detect=detect)


@pytest.fixture
def fake_detector(monkeypatch):
    """Install the stand-in detector in the object stage (its ``detect`` can be replaced)."""
    mod = fake_detector_module()
    monkeypatch.setattr(dobj, "get_detector", lambda name, **kw: mod.get_detector(name))
    # the stand-ins give boxes and scores only: windows (the object stage asks for classes)
    monkeypatch.setattr(dobj, "detect", lambda *a, return_classes=False, **kw: mod.detect(*a, **kw))
    return mod


RAW_CONF = {
    "output": "objects-test",
    "detector": {"name": "fake", "scales": [1.0]},
    "geometry": {"sources": ["OA", "RA"], "fusion_iou": 0.5},
    "descriptor": {"backbone": "raw", "pooling": "gem", "p": 3.0, "grid": 8, "resize_max": 320},
}


def write_images(root: Path, n: int) -> list[str]:
    names = []
    for i in range(n):
        img, _ = facade_image(i)
        name = f"sub/{i:02d}.png"
        (root / "sub").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / name), img[..., ::-1])
        names.append(name)
    return names


# --------------------------------------------------------------------------------------------
# Store
# --------------------------------------------------------------------------------------------


def test_write_objects_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    m, d = 5, 19
    quads = boxes_to_quads(rng.uniform(0, 100, (m, 4)))
    desc = rng.normal(size=(d, m)).astype(np.float32)
    vps = rng.normal(size=(3, 3))
    path = tmp_path / "objects.h5"
    io.write_objects(
        path,
        "db/0001.png",
        quads,
        rng.uniform(size=m),
        np.array(["O", "OA", "R", "RA", "OA"]),
        desc,
        vps,
        np.array([0, 1, 1]),
        np.array([[0, 1], [0, 2], [-1, -1], [0, 1], [0, 2]]),
        np.array([1, 2, -1, 1, 2]),
        {"detector": {"name": "x"}, "note": "hi"},
    )
    out = io.read_objects(path, "db/0001.png")
    expect = {
        "boxes": ((m, 4, 2), np.float32),
        "box_scores": ((m,), np.float32),
        "box_source": ((m,), np.uint8),
        "box_descriptors": ((d, m), np.float32),
        "vps": ((3, 3), np.float64),
        "vp_kinds": ((3,), np.int8),
        "box_vps": ((m, 2), np.int16),
        "box_plane": ((m,), np.int16),
    }
    for k, (shape, dtype) in expect.items():
        assert out[k].shape == shape, k
        assert out[k].dtype == dtype, k
    np.testing.assert_allclose(out["boxes"], quads)
    np.testing.assert_array_equal(out["box_source"], [0, 1, 2, 3, 1])
    np.testing.assert_allclose(out["box_descriptors"], desc)
    assert json.loads(out["attrs"]["detector"]) == {"name": "x"}
    assert out["attrs"]["note"] == "hi"
    assert io.names_in_store(path) == {"db/0001.png"}
    with pytest.raises(ValueError, match="descriptors"):
        io.write_objects(path, "bad", quads, np.ones(m), np.zeros(m), desc[:, :3])


def test_box_class_roundtrip_and_stores_without_it(tmp_path):
    """box_class round-trips; a store written without it, or before it existed, reads as
    windows; classes outside BOX_CLASSES are refused naming the image."""
    rng = np.random.default_rng(1)
    m, d = 4, 19
    quads = boxes_to_quads(rng.uniform(0, 100, (m, 4)))
    desc = rng.normal(size=(d, m)).astype(np.float32)
    path = tmp_path / "objects.h5"
    args = (quads, rng.uniform(size=m), np.zeros(m), desc)
    io.write_objects(path, "a.png", *args, box_class=np.array([0, 1, 2, 3]))
    out = io.read_objects(path, "a.png")
    assert out["box_class"].dtype == np.int8
    np.testing.assert_array_equal(out["box_class"], [0, 1, 2, 3])
    io.write_objects(path, "b.png", *args)  # written without the field: windows
    np.testing.assert_array_equal(io.read_objects(path, "b.png")["box_class"], np.zeros(m))
    io.write_objects(path, "c.png", *args, box_class=np.array([1, 1, 2, 0]))
    with h5py.File(path, "a") as f:  # a store from before object classes
        del f["c.png"]["box_class"]
    old = io.read_objects(path, "c.png")
    np.testing.assert_array_equal(old["box_class"], np.zeros(m))
    np.testing.assert_allclose(old["boxes"], quads)
    with pytest.raises(ValueError, match="bad.png.*box_class"):
        io.write_objects(path, "bad.png", *args, box_class=np.array([0, 1, 4, 0]))
    with pytest.raises(ValueError, match="bad.png.*box_class"):
        io.write_objects(path, "bad.png", *args, box_class=np.array([0, 1]))


def test_detector_classes_reach_the_store(tmp_path, monkeypatch):
    """A multi-class detector's class names map onto BOX_CLASSES in the store; a class the
    store does not know is refused naming the detector."""
    mod = fake_detector_module()
    multi = types.SimpleNamespace(name="multi", classes=("window", "sign", "door"))

    def detect(image, detector, scales=(1.0,), return_classes=False, **kw):
        boxes, scores = mod.detect(image, detector, scales)
        order = np.lexsort((boxes[:, 1], boxes[:, 0]))  # left to right: classes 0, 1, 2, 0, ...
        cls = np.empty(len(boxes), np.int64)
        cls[order] = np.arange(len(boxes)) % 3
        return (boxes, scores, cls) if return_classes else (boxes, scores)

    monkeypatch.setattr(dobj, "get_detector", lambda name, **kw: multi)
    monkeypatch.setattr(dobj, "detect", detect)
    images = tmp_path / "images"
    names = write_images(images, 1)
    conf = {**RAW_CONF, "geometry": {"sources": ["O"]}}
    out = io.read_objects(dobj.main(conf, images, objects_path=tmp_path / "o.h5"), names[0])
    _, gt = facade_image(0)
    order = np.lexsort((gt[:, 1], gt[:, 0]))
    iou = quad_iou(boxes_to_quads(gt[order]), out["boxes"])
    assert (iou.max(1) > 0.8).all()
    np.testing.assert_array_equal(out["box_class"][iou.argmax(1)], [0, 2, 1, 0, 2, 1])
    multi.classes = ("window", "tree")
    with pytest.raises(ValueError, match="multi.*tree"):
        dobj.ObjectPipeline(conf)


def test_import_detections_keeps_classes(tmp_path):
    """Class names in external detections reach the store's box_class (none given: window)."""
    images = tmp_path / "images"
    names = write_images(images, 1)
    _, gt = facade_image(0)
    cls = ["window", "door", "sign", "", "window", "arch"]
    lines = [f"{names[0]} {b[0]} {b[1]} {b[2]} {b[3]} 0.9 {c}".strip() for b, c in zip(gt, cls)]
    tpath = tmp_path / "dets.txt"
    tpath.write_text("\n".join(lines) + "\n")
    conf = {**RAW_CONF, "geometry": {"sources": ["O"]}}
    out = io.read_objects(dobj.import_detections(tpath, images, tmp_path / "o.h5", conf), names[0])
    iou = quad_iou(boxes_to_quads(gt), out["boxes"])
    assert (iou.max(1) > 0.9).all()
    np.testing.assert_array_equal(out["box_class"][iou.argmax(1)], [0, 1, 2, 0, 0, 3])
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{names[0]} 1 2 30 40 0.5 tree\n")
    with pytest.raises(ValueError, match="bad.txt:1.*tree"):
        external.read_detections(bad)
    coco = {
        "images": [{"id": 1, "file_name": "a.png"}],
        "categories": [{"id": 7, "name": "door"}, {"id": 9, "name": "window"}],
        "annotations": [
            {"image_id": 1, "bbox": [0, 0, 5, 9], "category_id": 7},
            {"image_id": 1, "bbox": [9, 0, 5, 5], "category_id": 9},
            {"image_id": 1, "bbox": [20, 0, 5, 5], "category": "sign", "score": 0.5},
            {"image_id": 1, "bbox": [30, 0, 5, 5]},
        ],
    }
    cpath = tmp_path / "c.json"
    cpath.write_text(json.dumps(coco))
    boxes, scores, classes = external.read_detections(cpath)["a.png"]
    np.testing.assert_array_equal(classes, [1, 0, 2, 0])
    np.testing.assert_allclose(boxes[0], [0, 0, 5, 9])
    coco["annotations"][0]["category_id"] = 8
    cpath.write_text(json.dumps(coco))
    with pytest.raises(ValueError, match="c.json.*category_id"):
        external.read_detections(cpath)


def test_pipeline_resumes_and_skips(tmp_path, fake_detector, monkeypatch):
    images = tmp_path / "images"
    names = write_images(images, 3)
    objects = tmp_path / "objects.h5"
    real = dobj.ObjectPipeline.process
    calls = []

    def failing(self, image, boxes=None, scores=None, name=""):
        calls.append(name)
        if len(calls) == 2:
            raise KeyboardInterrupt("simulated kill")
        return real(self, image, boxes, scores, name=name)

    monkeypatch.setattr(dobj.ObjectPipeline, "process", failing)
    with pytest.raises(KeyboardInterrupt):
        dobj.main(RAW_CONF, images, objects_path=objects)
    assert io.names_in_store(objects) == {names[0]}
    with h5py.File(objects, "r") as f:
        assert io.TMP_ROOT not in f
        assert set(f[names[0]].keys()) == set(io.OBJECT_KEYS)
    first = io.read_objects(objects, names[0])
    assert len(first["boxes"]) == 6  # all six GT windows, fused across sources

    calls.clear()
    monkeypatch.setattr(dobj.ObjectPipeline, "process", real)
    counted = []
    monkeypatch.setattr(
        dobj.ObjectPipeline,
        "process",
        lambda self, image, boxes=None, scores=None, name="": (
            counted.append(name) or real(self, image, boxes, scores, name=name)
        ),
    )
    dobj.main(RAW_CONF, images, objects_path=objects)
    assert counted == names[1:]  # the first image was skipped
    assert io.names_in_store(objects) == set(names)
    for i, n in enumerate(names):
        out = io.read_objects(objects, n)
        _, gt = facade_image(i)
        iou = quad_iou(boxes_to_quads(gt), out["boxes"])
        assert (iou.max(1) > 0.8).all(), n
        assert out["box_descriptors"].shape == (19, 6)
        np.testing.assert_allclose(np.linalg.norm(out["box_descriptors"], axis=0), 1, atol=1e-5)
        assert json.loads(out["attrs"]["descriptor"])["backbone"] == "raw"


def test_resume_takes_the_same_weights_by_another_path(tmp_path, fake_detector, monkeypatch):
    """A store whose descriptor weights were named by a relative path resumes with the same
    file named by its absolute path (the path is recorded, not compared); another setting is
    still refused, naming the file and the key, and the store is kept."""
    images = tmp_path / "images"
    names = write_images(images, 3)
    objects = tmp_path / "objects.h5"
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "raw.pth").write_bytes(b"weights")
    monkeypatch.chdir(tmp_path)
    rel = {**RAW_CONF, "descriptor": {**RAW_CONF["descriptor"], "weights": "w/raw.pth"}}
    dobj.main(rel, images, image_list=names[:1], objects_path=objects)
    first = io.read_objects(objects, names[0])["boxes"].copy()
    absolute = {**rel, "descriptor": {**rel["descriptor"], "weights": str(tmp_path / "w/raw.pth")}}
    dobj.main(absolute, images, objects_path=objects)
    assert io.names_in_store(objects) == set(names)
    np.testing.assert_array_equal(io.read_objects(objects, names[0])["boxes"], first)
    assert io.store_fingerprint(objects)["conf"]["descriptor"]["weights"] == "w/raw.pth"
    other = {**absolute, "descriptor": {**absolute["descriptor"], "grid": 4}}
    with pytest.raises(io.StoreError, match=r"objects\.h5.*conf\.descriptor\.grid"):
        dobj.main(other, images, objects_path=objects)
    assert io.names_in_store(objects) == set(names)


def test_corrupt_image_names_it_and_keeps_store(tmp_path, fake_detector):
    images = tmp_path / "images"
    names = write_images(images, 1)
    (images / "sub" / "zz_broken.png").write_bytes(b"not a png at all")
    objects = tmp_path / "objects.h5"
    with pytest.raises(ValueError, match="zz_broken.png"):
        dobj.main(RAW_CONF, images, objects_path=objects)
    assert io.names_in_store(objects) == {names[0]}
    assert len(io.read_objects(objects, names[0])["boxes"]) == 6


def test_blank_image_gives_empty_group(tmp_path, fake_detector):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "blank.png"), np.zeros((120, 160, 3), np.uint8))
    objects = dobj.main(RAW_CONF, images, export_dir=tmp_path)
    assert objects == tmp_path / "objects-test.h5"
    out = io.read_objects(objects, "blank.png")
    assert out["boxes"].shape == (0, 4, 2)
    assert out["box_descriptors"].shape == (19, 0)
    assert out["box_scores"].shape == (0,) and out["box_plane"].shape == (0,)


def _dark_window_detect(image, detector, scales=(1.0,)):
    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    _, _, st, _ = cv2.connectedComponentsWithStats(((gray < 80) & (gray > 0)).astype(np.uint8), 8)
    st = st[1:][st[1:, 4] >= 30]
    x0, y0 = st[:, 0].astype(np.float32), st[:, 1].astype(np.float32)
    boxes = np.stack([x0, y0, x0 + st[:, 2] - 1, y0 + st[:, 3] - 1], 1).reshape(-1, 4)
    return boxes, np.full(len(boxes), 0.9, np.float32)


def test_perspective_sources_fit_gt_quads_better(fake_detector, monkeypatch):
    monkeypatch.setattr(fake_detector, "detect", _dark_window_detect)
    r = render_corner()
    img = np.repeat(r.image[..., None], 3, -1)
    res = {}
    for sources in (["O"], ["OA"], ["R"], ["OA", "RA"]):
        conf = {**RAW_CONF, "geometry": {"sources": sources, "fusion_iou": 0.5}}
        out = dobj.ObjectPipeline(conf).process(img, name="corner")
        res[tuple(sources)] = out
        assert out["box_descriptors"].shape == (19, len(out["boxes"]))
    iou = {k: quad_iou(r.windows, v["boxes"]).max(1).mean() for k, v in res.items()}
    assert iou[("OA",)] > iou[("O",)] + 0.04, iou
    assert iou[("R",)] > iou[("O",)] + 0.04, iou
    assert iou[("OA", "RA")] > iou[("O",)] + 0.04, iou
    fused = res[("OA", "RA")]
    assert set(fused["box_source"].tolist()) <= {1, 3}
    kinds = fused["vp_kinds"]
    assert fused["vps"].shape == (len(kinds), 3) and {0, 1} <= set(kinds.tolist())
    # adjusted boxes point at a vertical and a horizontal VP; box_plane is the horizontal one
    adj = fused["box_vps"]
    assert (kinds[adj[:, 0]] == 0).all() and (kinds[adj[:, 1]] == 1).all()
    np.testing.assert_array_equal(fused["box_plane"], adj[:, 1])
    assert len(np.unique(fused["box_plane"])) == 2  # both facades


def test_main_with_real_mser_detector(tmp_path):
    r = render_corner()
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im" / "corner.png"), r.image)
    conf = dobj.confs["mser-raw"]
    conf = {**conf, "detector": {**conf["detector"], "scales": [1.0]}}
    objects = dobj.main(conf, tmp_path / "im", export_dir=tmp_path)
    assert objects.name == "objects-mser-raw.h5"
    out = io.read_objects(objects, "corner.png")
    iou = quad_iou(r.windows, out["boxes"])
    assert (iou.max(1) > 0.5).mean() > 0.7, iou.max(1)
    assert (
        set(out["box_source"].tolist()) <= {0, 1, 2, 3} and len(out["boxes"]) >= len(r.windows) // 2
    )
    assert json.loads(out["attrs"]["detector"])["name"] == "mser"
    np.testing.assert_allclose(np.linalg.norm(out["box_descriptors"], axis=0), 1, atol=1e-5)


def test_list_images_and_missing(tmp_path):
    names = write_images(tmp_path, 2)
    assert io.list_images(tmp_path) == names
    assert io.list_images(tmp_path, [names[1]]) == [names[1]]
    with pytest.raises(FileNotFoundError, match="nope.png"):
        io.list_images(tmp_path, ["nope.png"])


def test_fuse_boxes_removes_duplicates():
    q = boxes_to_quads(np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30]], float))
    keep = dobj.fuse_boxes(q, np.array([0.5, 0.9, 0.3]), 0.5)
    np.testing.assert_array_equal(keep, [1, 2])
    # equal scores: the lower priority value (e.g. an adjusted box) wins
    keep = dobj.fuse_boxes(q, np.array([0.5, 0.5, 0.3]), 0.5, priority=np.array([3, 0, 0]))
    np.testing.assert_array_equal(keep, [1, 2])
    keep = dobj.fuse_boxes(q, np.array([0.5, 0.5, 0.3]), 0.5, priority=np.array([0, 3, 0]))
    np.testing.assert_array_equal(keep, [0, 2])
    assert len(dobj.fuse_boxes(q, np.ones(3), 0.5, max_boxes=1)) == 1
    iou = quad_iou(q, q)
    np.testing.assert_allclose(iou[0, 1], 90 / 110, atol=1e-6)
    # corner order and orientation do not matter; disjoint quads give 0
    np.testing.assert_allclose(quad_iou(q[:1, ::-1], np.roll(q[1:2], 1, 1)), 90 / 110)
    assert iou[0, 2] == 0 and iou.shape == (3, 3)


def test_plot_objects(tmp_path):
    img, boxes = facade_image(0)
    q = boxes_to_quads(boxes)
    objs = {"boxes": q, "box_source": np.array([0, 1, 2, 3, 1, 0], np.uint8)}
    out = tmp_path / "fig.png"
    plot_objects(img, objs, path=out)
    drawn = cv2.imread(str(out))
    assert drawn is not None and drawn.shape[0] > 100


# --------------------------------------------------------------------------------------------
# Descriptors
# --------------------------------------------------------------------------------------------


def test_gem_quad_equals_rectified_content():
    rng = np.random.default_rng(1)
    # smooth positive content so that resampling errors stay small
    small = rng.uniform(0.2, 1.0, (6, 8, 3)).astype(np.float32)
    rect = cv2.resize(small, (160, 120), interpolation=cv2.INTER_CUBIC).clip(0.05, None)
    quad = np.array([[200, 80], [330, 110], [320, 260], [190, 230]], np.float32)
    src = np.array([[-0.5, -0.5], [159.5, -0.5], [159.5, 119.5], [-0.5, 119.5]], np.float32)
    H = cv2.getPerspectiveTransform(src, quad + 0.0)
    warped = cv2.warpPerspective(rect, H, (480, 360), flags=cv2.INTER_LINEAR)
    dense_w = torch.from_numpy(warped.transpose(2, 0, 1).copy())[None]
    dense_r = torch.from_numpy(rect.transpose(2, 0, 1).copy())[None]
    full = src[None]
    for pooling in ("gem", "avg"):
        a = dd.pool_quads(dense_w, quad[None], (480, 360), pooling, p=3, grid=16, normalize=False)
        b = dd.pool_quads(dense_r, full, (160, 120), pooling, p=3, grid=16, normalize=False)
        np.testing.assert_allclose(a, b, rtol=0.02)
    # the bounding rectangle of the quad would not give the same descriptor
    bbox = boxes_to_quads(quads_to_boxes(quad[None]))
    c = dd.pool_quads(dense_w, bbox, (480, 360), "avg", grid=16, normalize=False)
    b = dd.pool_quads(dense_r, full, (160, 120), "avg", grid=16, normalize=False)
    assert np.abs(c - b).max() > 0.05


def test_gem_p1_is_average_and_large_p_tends_to_max():
    rng = np.random.default_rng(2)
    dense = torch.from_numpy(rng.uniform(0.1, 1, (1, 5, 40, 50)).astype(np.float32))
    quads = boxes_to_quads(np.array([[3, 4, 30, 25], [10, 10, 45, 35]], float))
    g1 = dd.pool_quads(dense, quads, (50, 40), "gem", p=1)
    avg = dd.pool_quads(dense, quads, (50, 40), "avg")
    np.testing.assert_allclose(g1, avg, atol=1e-5)
    g3 = dd.pool_quads(dense, quads, (50, 40), "gem", p=3, normalize=False)
    a = dd.pool_quads(dense, quads, (50, 40), "avg", normalize=False)
    g50 = dd.pool_quads(dense, quads, (50, 40), "gem", p=50, normalize=False)
    assert (g3 > a).all() and (g50 > g3).all()


def test_degenerate_quads_are_nan_free():
    img, _ = textured_windows()
    quads = np.array(
        [
            [[10, 10], [60, 10], [60, 70], [10, 70]],  # fine
            [[5, 5], [5, 5], [5, 5], [5, 5]],  # zero area
            [[-300, -300], [-200, -300], [-200, -200], [-300, -200]],  # outside
            [[np.nan, 1], [2, 2], [3, 3], [4, 4]],  # nan
            [[0, 0], [50, 50], [50, 0], [0, 50]],  # self-intersecting
            [[470, 350], [520, 350], [520, 400], [470, 400]],  # mostly outside
        ],
        np.float32,
    )
    desc = dd.describe_boxes(img, quads, "raw")
    assert desc.shape == (19, 6) and desc.dtype == np.float32
    assert np.isfinite(desc).all()
    norms = np.linalg.norm(desc, axis=0)
    np.testing.assert_allclose(norms[[0, 5]], 1, atol=1e-5)
    np.testing.assert_allclose(norms[[1, 2, 3]], 0, atol=1e-7)
    assert dd.describe_boxes(img, np.zeros((0, 4, 2)), "raw").shape == (19, 0)


def _homography_pair():
    img0, q0 = textured_windows(3)
    h, w = img0.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = np.float32([[30, 20], [w - 10, 45], [w - 40, h - 30], [10, h - 5]])
    H = cv2.getPerspectiveTransform(src, dst)
    img1 = cv2.warpPerspective(img0, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=(90, 90, 90))
    q1 = cv2.perspectiveTransform(q0.reshape(-1, 1, 2), H).reshape(-1, 4, 2)
    return img0, q0, img1, q1


def _assert_matches_diagonal(d0: np.ndarray, d1: np.ndarray) -> None:
    sim = d0.T @ d1
    m = len(sim)
    assert (sim.argmax(1) == np.arange(m)).all(), sim.round(3)
    off = sim[~np.eye(m, dtype=bool)].reshape(m, m - 1)
    assert (np.diag(sim) > off.max(1)).all()


def test_raw_descriptors_identify_windows_under_homography():
    img0, q0, img1, q1 = _homography_pair()
    d0 = dd.describe_boxes(img0, q0, "raw", pooling="gem", p=3)
    d1 = dd.describe_boxes(img1, q1, "raw", pooling="gem", p=3)
    _assert_matches_diagonal(d0, d1)


@pytest.mark.shared
def test_aliked_backbone_loads_real_weights(shared):
    weights = shared("weights", "aliked", "aliked-n16.pth")
    bb = dd.get_backbone("aliked", weights, resize_max=320)
    assert bb.dim == 128
    img0, q0, img1, q1 = _homography_pair()
    d0 = dd.describe_boxes(img0, q0, bb)
    d1 = dd.describe_boxes(img1, q1, bb)
    assert d0.shape == (128, len(q0)) and np.isfinite(d0).all()
    np.testing.assert_allclose(np.linalg.norm(d0, axis=0), 1, atol=1e-5)
    _assert_matches_diagonal(d0, d1)


def test_backbone_without_weights_names_location(tmp_path, monkeypatch):
    monkeypatch.setenv("OGUL_WEIGHTS_DIR", str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="missing/d2net/d2_tf.pth"):
        dd.get_backbone("d2net")
    monkeypatch.delenv("OGUL_WEIGHTS_DIR")
    with pytest.raises(FileNotFoundError, match="not downloaded"):
        dd.get_backbone("d2net")
    with pytest.raises(FileNotFoundError, match="nothere.pth"):
        dd.get_backbone("aliked", tmp_path / "nothere.pth")
    with pytest.raises(ValueError, match="Unknown box-descriptor backbone"):
        dd.get_backbone("vgg")


def test_d2net_loads_checkpoint_and_gives_512d(tmp_path):
    gen = torch.Generator().manual_seed(0)
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in dd.D2NetModel().state_dict().items()}
    state = {k: 0.05 * torch.randn(shape, generator=gen) for k, shape in shapes.items()}
    # the layout of D2-Net's released checkpoints: {'model': {'dense_feature_extraction...': w}}
    ckpt = {"model": state}
    path = tmp_path / "d2_random.pth"
    torch.save(ckpt, path)
    bb = dd.get_backbone("d2net", path, resize_max=64)
    for k, v in state.items():
        torch.testing.assert_close(bb.net.state_dict()[k], v)
    img, q = textured_windows()
    dense = bb(img)
    # 64×48 input, two max-pools (/4) then pool3 avg with stride 1 (-1): 15×11, 512 channels
    assert tuple(dense.shape) == (1, 512, 11, 15)
    desc = dd.describe_boxes(img, q, bb, dense=dense)
    assert desc.shape == (512, len(q)) and np.isfinite(desc).all()
    bad = tmp_path / "bad.pth"
    torch.save({"model": {"foo.weight": torch.zeros(1)}}, bad)
    with pytest.raises(RuntimeError, match="bad.pth"):
        dd.D2NetBackbone(bad)


# --------------------------------------------------------------------------------------------
# External detections
# --------------------------------------------------------------------------------------------


def test_import_coco_and_txt(tmp_path):
    images = tmp_path / "images"
    names = write_images(images, 2)
    _, gt0 = facade_image(0)
    _, gt1 = facade_image(1)
    coco = {
        "images": [{"id": 7, "file_name": names[0]}, {"id": 9, "file_name": names[1]}],
        "annotations": [
            {
                "image_id": 7,
                "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])],
                "score": 0.8,
            }
            for b in gt0
        ],
    }
    cpath = tmp_path / "dets.json"
    cpath.write_text(json.dumps(coco))
    conf = {**RAW_CONF, "geometry": {"sources": ["OA", "RA"]}}
    obj = dobj.import_detections(cpath, images, tmp_path / "coco.h5", conf)
    out0 = io.read_objects(obj, names[0])
    np.testing.assert_allclose(np.sort(quads_to_boxes(out0["boxes"]), 0), np.sort(gt0, 0), atol=1.5)
    np.testing.assert_allclose(out0["box_scores"], 0.8)
    assert set(out0["box_source"].tolist()) <= {0, 1}
    assert json.loads(out0["attrs"]["detector"])["name"] == "external"
    assert io.read_objects(obj, names[1])["boxes"].shape == (0, 4, 2)  # listed, no boxes

    lines = [f"{names[1]} {b[0]} {b[1]} {b[2]} {b[3]} 0.7" for b in gt1[:4]]
    tpath = tmp_path / "dets.txt"
    tpath.write_text("# name x0 y0 x1 y1 score\n" + "\n".join(lines) + "\n")
    obj = dobj.import_detections(tpath, images, tmp_path / "txt.h5", conf)
    assert io.names_in_store(obj) == {names[1]}
    out1 = io.read_objects(obj, names[1])
    assert len(out1["boxes"]) == 4 and out1["box_descriptors"].shape == (19, 4)

    ddir = tmp_path / "per_image" / "sub"
    ddir.mkdir(parents=True)
    (ddir / "00.txt").write_text("\n".join(" ".join(map(str, b)) for b in gt0[:2]))
    dets = external.read_detections(tmp_path / "per_image", "auto", names)
    assert set(dets) == {names[0]} and dets[names[0]][0].shape == (2, 4)
    np.testing.assert_allclose(dets[names[0]][1], 1.0)


def test_import_city_gt_boxes_recovers_perspective_quads(tmp_path):
    conf = {**tiny_conf, "num_db": 3, "num_queries_day": 0, "num_queries_night": 1}
    city = generate_city(tmp_path / "city", conf)
    gt = json.loads((city / "gt" / "windows.json").read_text())
    names = sorted(n for n, q in gt.items() if len(q) >= 3)
    assert names, "the tiny city shows no windows"
    lines = []
    for n in names:
        for x0, y0, x1, y1 in quads_to_boxes(np.array(gt[n], np.float32)):
            lines.append(f"{n} {x0} {y0} {x1} {y1} 1.0")
    dets = tmp_path / "gt_boxes.txt"
    dets.write_text("\n".join(lines))
    obj = dobj.import_detections(dets, city / "images", tmp_path / "o.h5", RAW_CONF)
    iou_o, iou_oa = [], []
    for n in names:
        out = io.read_objects(obj, n)
        g = np.array(gt[n], np.float32)
        assert len(out["boxes"]) == len(g)
        axis = boxes_to_quads(quads_to_boxes(g))
        iou_o.append(np.diag(quad_iou(g, axis)))
        iou_oa.append(quad_iou(g, out["boxes"]).max(1))
        src = out["box_source"]
        assert set(src.tolist()) <= {0, 1}
        # boxes that could not be adjusted are stored axis-aligned, without VPs
        not_adj = src == 0
        np.testing.assert_allclose(
            out["boxes"][not_adj], boxes_to_quads(quads_to_boxes(out["boxes"][not_adj]))
        )
        assert (out["box_vps"][~not_adj] >= 0).all()
    iou_o, iou_oa = np.concatenate(iou_o), np.concatenate(iou_oa)
    assert iou_oa.mean() > iou_o.mean() + 0.05, (iou_o.mean(), iou_oa.mean())
    assert np.median(iou_oa) > 0.95


def test_import_unknown_image_errors(tmp_path):
    images = tmp_path / "images"
    write_images(images, 1)
    tpath = tmp_path / "dets.txt"
    tpath.write_text("sub/00.png 1 2 30 40 0.5\nghost/img.jpg 1 2 3 4 0.9\n")
    with pytest.raises(ValueError, match="ghost/img.jpg"):
        dobj.import_detections(tpath, images, tmp_path / "o.h5", RAW_CONF)
    assert not (tmp_path / "o.h5").exists()
    bad = tmp_path / "bad.txt"
    bad.write_text("sub/00.png 1 2 three 4\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        external.read_detections(bad)


def test_rectified_boxes_kept_only_in_their_planes_columns():
    from ogul_hloc.detect_objects import _in_plane_columns

    quads = np.array(
        [[[x - 5, 10], [x + 5, 10], [x + 5, 20], [x - 5, 20]] for x in (20, 50, 80)], np.float32
    )
    mask = np.zeros(100, bool)
    mask[:30] = mask[70:] = True  # a plane made of two runs of columns
    assert _in_plane_columns(quads, mask, 100).tolist() == [True, False, True]
    assert _in_plane_columns(quads, (0, 99), 100).tolist() == [True, True, True]
