"""Window detectors: label parsing, NMS, evaluation, training loop, committed weights, MSER."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ogul_hloc.detection.detector import (
    WEIGHTS_PATH,
    WindowDetector,
    detect,
    get_detector,
    load_window_detector,
    mirror_output,
    nms,
)
from ogul_hloc.detection.evaluate import (
    average_precision,
    box_iou,
    evaluate_detections,
    evaluate_quads,
)
from ogul_hloc.detection.labelme import (
    SPLIT_PATH,
    WINDOW_RGB,
    Sample,
    boxes_from_label_map,
    is_night,
    load_split,
    read_rgb,
)
from ogul_hloc.detection.model import WindowNet
from ogul_hloc.geometry.quads import boxes_to_quads, quad_iou
from ogul_hloc.synth import generate_city, tiny_conf

torch.set_num_threads(1)
cv2.setNumThreads(1)


def render_facade(
    seed: int = 0, size: tuple[int, int] = (480, 640), rows: int = 3, cols: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic facade: textured wall with a grid of framed dark windows; (image, boxes)."""
    rng = np.random.default_rng(seed)
    h, w = size
    wall = np.array([170, 120, 95], np.float32) + rng.normal(0, 6, (h, w, 1)).astype(np.float32)
    img = np.clip(wall + rng.normal(0, 4, (h, w, 3)), 0, 255)
    img[(np.arange(h) % 14 == 0)] *= 0.85  # brick courses
    boxes = []
    mx, my = w * 0.08, h * 0.1
    cw, ch = (w - 2 * mx) / cols, (h - 2 * my) / rows
    ww, wh = cw * 0.5, ch * 0.6
    for r in range(rows):
        for c in range(cols):
            x0 = int(mx + c * cw + (cw - ww) / 2)
            y0 = int(my + r * ch + (ch - wh) / 2)
            x1, y1 = int(x0 + ww), int(y0 + wh)
            img[y0 - 3 : y1 + 3, x0 - 3 : x1 + 3] = (235, 235, 225)  # frame
            glass = np.linspace(40, 80, y1 - y0)[:, None, None] * np.array([0.8, 0.9, 1.0])
            img[y0:y1, x0:x1] = glass
            img[y0:y1, (x0 + x1) // 2 - 1 : (x0 + x1) // 2 + 1] = (220, 220, 210)  # mullion
            boxes.append([x0 - 3.5, y0 - 3.5, x1 + 2.5, y1 + 2.5])
    return img.astype(np.uint8), np.array(boxes, np.float32)


def recall50(pred: np.ndarray, gt: np.ndarray) -> float:
    """Fraction of GT boxes covered by a prediction with IoU >= 0.5."""
    if len(gt) == 0:
        return float("nan")
    if len(pred) == 0:
        return 0.0
    return float((box_iou(gt, pred).max(1) >= 0.5).mean())


# --------------------------------------------------------------------------- label parsing
def test_label_boxes_8_connectivity_and_min_area():
    lab = np.zeros((60, 80, 3), np.uint8)
    lab[:] = (128, 0, 0)  # building
    win = np.array(WINDOW_RGB, np.uint8)
    lab[5:15, 5:15] = win  # 10x10 square, area 100
    lab[20:26, 30:36] = win  # 6x6 = 36 ...
    lab[26:32, 36:42] = win  # ... touching diagonally: one 8-connected component, 72 px
    lab[40:45, 60:65] = win  # 5x5 = 25 < 30: dropped
    lab[40:50, 5:8] = win  # 10x3 = 30: kept (area >= 30)
    lab[50:58, 60:70] = (128, 128, 0)  # a door: not a window
    boxes = boxes_from_label_map(lab)
    got = sorted(map(tuple, boxes.tolist()))
    expect = sorted([(4.5, 4.5, 14.5, 14.5), (29.5, 19.5, 41.5, 31.5), (4.5, 39.5, 7.5, 49.5)])
    assert got == expect
    assert boxes.dtype == np.float32
    assert boxes_from_label_map(np.zeros((10, 10, 3), np.uint8)).shape == (0, 4)


def test_split_fixed_and_night_in_both():
    split = load_split()
    tr, va = set(split["train"]), set(split["val"])
    assert tr.isdisjoint(va) and len(va) > 0
    assert any(is_night(n) for n in tr) and any(is_night(n) for n in va)
    d = json.loads(SPLIT_PATH.read_text())
    assert d["n_train"] == len(tr) and d["n_val"] == len(va)
    from ogul_hloc.detection.labelme import make_split

    again = make_split(sorted(tr | va), seed=d["seed"])
    assert again == {"train": split["train"], "val": split["val"]}


# --------------------------------------------------------------------------- NMS / metrics
def test_nms_known_boxes():
    boxes = np.array(
        [[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 10.5], [21, 20, 31, 30]],
        np.float32,
    )
    scores = np.array([0.9, 0.8, 0.7, 0.95, 0.5], np.float32)
    keep = nms(boxes, scores, 0.5)
    # 3 (0.95) suppresses 0 and 1 (IoU 0.95, 0.65); 2 suppresses 4 (IoU 0.82)
    assert keep.tolist() == [3, 2]
    assert nms(boxes, scores, 0.99).tolist() == [3, 0, 1, 2, 4]
    assert nms(np.zeros((0, 4)), np.zeros(0)).shape == (0,)


def test_ap_recall_and_quad_iou():
    gt = {"a": np.array([[0, 0, 10, 10], [20, 0, 30, 10]], np.float32)}
    perfect = {"a": (gt["a"].copy(), np.array([0.9, 0.8]))}
    r = evaluate_detections(perfect, gt, 0.5)
    assert r["ap50"] == pytest.approx(1.0) and r["recall50"] == 1.0
    # a false positive ranked first halves precision at the first recall step
    fp_first = {"a": (np.vstack([[50, 50, 60, 60], gt["a"]]), np.array([0.99, 0.9, 0.8]))}
    r = evaluate_detections(fp_first, gt, 0.85)
    assert r["ap50"] == pytest.approx(2 / 3)
    assert r["recall50"] == 0.5 and r["per_image"]["a"] == {"gt": 2, "tp": 1, "fp": 1}
    assert average_precision(np.zeros(0, bool), np.zeros(0), 3) == 0.0
    sq = boxes_to_quads(np.array([[0, 0, 2, 2]], np.float32))
    half = boxes_to_quads(np.array([[1, 0, 3, 2]], np.float32))
    assert quad_iou(sq, half, any_order=True)[0, 0] == pytest.approx(1 / 3, abs=1e-5)
    rot = np.array([[[1, 0], [2, 1], [1, 2], [0, 1]]], np.float32)  # diamond in the square
    assert quad_iou(sq, rot, any_order=True)[0, 0] == pytest.approx(0.5, abs=1e-5)
    shuffled = sq[:, [2, 0, 3, 1]]  # corners in no particular order
    assert quad_iou(sq, shuffled, any_order=True)[0, 0] == pytest.approx(1.0)
    rq = evaluate_quads({"a": (boxes_to_quads(gt["a"]), np.array([0.9, 0.8]))},
                        {"a": boxes_to_quads(gt["a"])})  # fmt: skip
    assert rq["ap50"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- training loop
def test_training_loop_loss_decreases(tmp_path):
    from ogul_hloc.detection.train import loss_fn, make_batch, train

    small = {"widths": [8, 16, 24, 32, 48], "blocks": [0, 1, 1, 1, 1], "neck": 16}

    samples = [Sample(f"f{i}", *render_facade(i, (256, 320)), 1.0) for i in range(3)]
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    batch = make_batch(samples, 4, 128, rng)
    assert batch["heat"].max() == 1.0 and batch["image"].shape == (4, 3, 128, 128)
    from ogul_hloc.detection.model import build_model

    model = build_model(small)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = loss_fn(model(batch["image"]), batch)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-3:]) < 0.7 * losses[0], losses
    # the time-budgeted loop runs, checkpoints atomically and the checkpoint loads
    out = tmp_path / "wn.pt"
    res = train(samples, out, max_steps=3, batch=2, crop=128, log_every=1, config=small)
    assert res["steps"] == 3 and out.is_file() and not (tmp_path / "wn.pt.tmp").exists()
    det = WindowDetector.from_file(out)
    assert det.meta["steps"] == 3
    b, s = detect(samples[0].image, det, scales=(1.0,), score_threshold=0.0)
    assert b.dtype == np.float32 and s.dtype == np.float32 and b.shape == (len(s), 4)


# --------------------------------------------------------------------------- committed weights
def test_committed_weights_load_small_and_licensed():
    assert WEIGHTS_PATH.is_file(), "committed weights missing"
    assert WEIGHTS_PATH.stat().st_size < 10 * 2**20
    det = load_window_detector()
    assert 0.0 < det.score_threshold < 1.0
    assert "research" in det.meta.get("licence", "").lower()
    readme = (WEIGHTS_PATH.parent / "README.md").read_text().lower()
    assert "non-commercial" in readme and "labelmefacade" in readme


def _synthetic_city(tmp_path: Path):
    """Generated synthetic city day images with their GT quads."""
    conf = dict(tiny_conf)
    conf.update(num_queries_day=0, num_queries_night=0)  # db views are unchanged by this
    root = generate_city(tmp_path / "city", conf)
    quads = json.loads((root / "gt" / "windows.json").read_text())
    return [(read_rgb(root / "images" / n), np.asarray(q, np.float32).reshape(-1, 4, 2))
            for n, q in sorted(quads.items()) if n.startswith("db/")]  # fmt: skip


def test_committed_weights_detect_drawn_facade():
    det = load_window_detector()
    for seed in (1, 2):
        img, boxes = render_facade(seed)
        b, s = detect(img, det)
        assert recall50(b, boxes) >= 0.8
        assert np.all(s >= det.score_threshold)


def test_checkpoint_classes_reach_the_detections(tmp_path):
    """A checkpoint's class names name its heatmap channels; without any the detector finds
    windows only (the committed weights); NMS runs per class."""
    assert load_window_detector().classes == ("window",)
    net = WindowNet(widths=(8, 8, 8, 8, 8), blocks=(0, 0, 0, 0, 0), neck=8, n_classes=3)
    path = tmp_path / "ck.pt"
    ckpt = {"state_dict": net.state_dict(), "config": net.config, "meta": {}}
    torch.save({**ckpt, "classes": ["window", "sign", "door"]}, path)
    det = WindowDetector.from_file(path, base_size=None, device="cpu")
    assert det.classes == ("window", "sign", "door")
    # a stub network: a sign peak at cell (10, 12), a window peak at (3, 4) and a door peak on
    # the window's cell (another class: NMS keeps it), boxes 5 x 3 cells
    out = torch.zeros((1, 7, 32, 32))
    out[0, :3] = -10.0
    out[0, 1, 10, 12], out[0, 0, 3, 4], out[0, 2, 3, 4] = 4.0, 2.0, 1.0
    out[0, 3], out[0, 4] = float(np.log(5.0)), float(np.log(3.0))
    det.model = lambda x: out
    img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), np.uint8)
    boxes, _, cls = detect(img, det, scales=(1.0,), score_threshold=0.5, return_classes=True)
    np.testing.assert_array_equal(cls, [1, 0, 2])  # by score: sign, window, door
    # the map is rounded to detector.MAP_STEP before decoding: sizes move by well under 0.01 px
    expected = [12 * 4 + 1.5 - 10, 10 * 4 + 1.5 - 6, 59.5, 47.5]
    np.testing.assert_allclose(boxes[0], expected, atol=0.01)
    np.testing.assert_allclose(boxes[1], boxes[2])
    assert len(detect(img, det, scales=(1.0,), score_threshold=0.5)) == 2  # boxes, scores
    # mirroring negates the x offset, the channel after the log sizes
    mo = mirror_output(torch.arange(7 * 2 * 4, dtype=torch.float32).reshape(7, 2, 4))
    assert mo[5, 0, 0] == -(5 * 8 + 3) and mo[4, 0, 0] == 4 * 8 + 3 and mo[6, 0, 0] == 6 * 8 + 3


def test_mirrored_inference_is_mirror_equivariant():
    # with the mirrored pass averaged in, detecting on a mirrored image gives the mirrored boxes
    # (an image whose sides are multiples of 32 at each scale: no padding breaks the symmetry)
    img, _ = render_facade(1, size=(384, 512))
    det = WindowDetector.from_file(WEIGHTS_PATH, 512, flip_scales=(1.0, 2.0))
    b, s = detect(img, det, score_threshold=0.1)
    bm, sm = detect(np.ascontiguousarray(img[:, ::-1]), det, score_threshold=0.1)
    assert len(b) >= 5 and len(b) == len(bm)
    mirrored = np.stack([511 - bm[:, 2], bm[:, 1], 511 - bm[:, 0], bm[:, 3]], 1)
    key = np.lexsort((b[:, 1], b[:, 0]))
    keym = np.lexsort((mirrored[:, 1], mirrored[:, 0]))
    np.testing.assert_allclose(mirrored[keym], b[key], atol=0.05)
    np.testing.assert_allclose(sm[keym], s[key], atol=1e-4)
    # without it the network alone is not equivariant
    plain = WindowDetector.from_file(WEIGHTS_PATH, 512, flip_scales=())
    assert not np.allclose(detect(img, plain, score_threshold=0.1)[1].sum(), s.sum(), atol=1e-3)


def test_committed_weights_detect_synthetic_city(tmp_path):
    """The trained detector finds the GT window quads of synthetic renders (recall >= 0.8)."""
    det = load_window_detector()
    items = _synthetic_city(tmp_path)
    preds, gts = {}, {}
    for i, (img, quads) in enumerate(items):
        b, s = detect(img, det, scales=(1.0, 2.0))
        preds[str(i)] = (boxes_to_quads(b), s)
        gts[str(i)] = quads
    r = evaluate_quads(preds, gts, det.score_threshold)
    assert r["n_gt"] >= 10
    assert r["recall50"] >= 0.8, r


# --------------------------------------------------------------------------- MSER + degenerate
def test_mser_without_weights_returns_boxes():
    det = get_detector("mser")
    img, boxes = render_facade(3)
    b, s = detect(img, det, scales=(1.0,), score_threshold=0.0)
    assert len(b) > 0 and b.shape == (len(s), 4) and np.all(np.diff(s) <= 0)
    assert recall50(b, boxes) >= 0.5


@pytest.mark.parametrize("name", ["windownet", "mser"])
def test_blank_and_tiny_images_give_empty(name):
    det = get_detector(name)
    for img in (np.zeros((300, 400, 3), np.uint8), np.full((300, 400, 3), 200, np.uint8),
                np.zeros((1, 1, 3), np.uint8), np.zeros((5, 7, 3), np.uint8)):  # fmt: skip
        b, s = detect(img, det)
        assert b.shape == (0, 4) and s.shape == (0,)
    noisy_tiny = np.random.default_rng(0).integers(0, 255, (6, 9, 3), dtype=np.uint8)
    b, s = detect(noisy_tiny, det)
    assert b.shape[1] == 4 and len(b) == len(s)
    with pytest.raises(KeyError):
        get_detector("nonexistent")


def test_corrupt_image_error_names_file(tmp_path):
    bad = tmp_path / "broken_image.jpg"
    bad.write_bytes(b"\xff\xd8\xff not really a jpeg")
    with pytest.raises(ValueError, match="broken_image.jpg"):
        read_rgb(bad)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_rgb(tmp_path / "missing.png")


def labelme_folder(root: Path, n: int = 2) -> dict[str, int]:
    """Rendered facades in LabelMeFacade layout (the second one named as a night image)."""
    (root / "images").mkdir()
    (root / "labels").mkdir()
    n_gt = {}
    for i in range(n):
        img, boxes = render_facade(10 + i, (240, 320), rows=2, cols=3)
        lab = np.zeros_like(img)
        for x0, y0, x1, y1 in np.round(boxes + 0.5).astype(int):
            lab[y0:y1, x0:x1] = WINDOW_RGB
        name = f"facade{i}" if i == 0 else f"x_barcelona_spain_night_{i}"
        cv2.imwrite(str(root / "images" / f"{name}.jpg"), img[..., ::-1])
        cv2.imwrite(str(root / "labels" / f"{name}.png"), lab[..., ::-1])
        n_gt[f"{name}.jpg"] = len(boxes)
    return n_gt


def test_calibration_stores_a_threshold_per_inference_mode(tmp_path):
    import shutil

    from ogul_hloc.detection.train import calibrate

    labelme_folder(tmp_path)
    weights = tmp_path / "wn.pt"
    shutil.copy(WEIGHTS_PATH, weights)
    names = sorted(p.name for p in (tmp_path / "images").iterdir())
    res = calibrate(weights, tmp_path, names, tmp_path / "wn.val.json", flip_scales=(2.0,))
    assert set(res["modes"]) == {"plain", "mirror@2"} and res["flip_scales"] == [2.0]
    assert json.loads((tmp_path / "wn.val.json").read_text())["modes"].keys() == res["modes"].keys()
    for mode in res["modes"].values():
        assert mode["day"]["recall50"] >= 0.8
    det = WindowDetector.from_file(weights)
    assert det.flip_scales == (2.0,)
    assert det.score_threshold == pytest.approx(res["modes"]["mirror@2"]["score_threshold"])
    plain = WindowDetector.from_file(weights, flip_scales=())
    assert plain.score_threshold == pytest.approx(res["modes"]["plain"]["score_threshold"])


def test_benchmark_on_generated_folder(tmp_path):
    from ogul_hloc.benchmarks.detection import run_detection_benchmark

    n_gt = labelme_folder(tmp_path)
    out = tmp_path / "res.json"
    res = run_detection_benchmark(tmp_path / "images", tmp_path / "labels", out, ("mser",))
    saved = json.loads(out.read_text())
    e = saved["detectors"]["mser"]
    assert set(e) >= {"ap50", "recall50", "per_image"}
    assert {k: v["gt"] for k, v in e["per_image"].items()} == n_gt
    assert 0 <= e["ap50"] <= 1 and res["detectors"]["mser"]["recall50"] == e["recall50"]
    assert "day" in e and "night" in e
    (tmp_path / "images" / "facade0.jpg").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="facade0.jpg"):
        run_detection_benchmark(tmp_path / "images", tmp_path / "labels", None, ("mser",))


def test_fuse_batchnorm_is_exact():
    from ogul_hloc.detection.model import build_model, fuse_batchnorm

    torch.manual_seed(0)
    m = build_model({"widths": [8, 16, 24, 32, 48], "blocks": [0, 1, 1, 1, 1], "neck": 16})
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-1, 1)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-1, 1)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        ref = m.eval()(x)
        fused = fuse_batchnorm(m)
        assert not any(isinstance(q, torch.nn.BatchNorm2d) for q in fused.modules())
        assert torch.allclose(fused(x), ref, atol=1e-4)
