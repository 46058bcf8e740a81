"""Multi-class detection: YOLO labels, per-class targets/loss/decoding, warm start, resume,
extended night augmentation and the per-class detection benchmark (CLI)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ogul_hloc import logger
from ogul_hloc.benchmarks.detection import _class_metrics
from ogul_hloc.detection.datasets import facade_mask, read_yolo_boxes
from ogul_hloc.detection.detector import WindowDetector, detect
from ogul_hloc.detection.labelme import Sample
from ogul_hloc.detection.model import STRIDE, build_model, decode
from ogul_hloc.detection.train import (
    NightRendering,
    PseudoLabels,
    dataset_shares,
    floodlit_facade,
    ground_floor,
    initial_model,
    lamp_row,
    lit_shop_fronts,
    loss_fn,
    low_light_capture,
    make_batch,
    make_targets,
    night_augment_extended,
    projection_mapping,
    resume_path,
    resumed_night,
    save_checkpoint,
    train,
    wall_projection,
    water_reflection,
)
from ogul_hloc.utils.io import InputError
from tests.conftest import run_ogul
from tests.test_detector import render_facade

REPO = Path(__file__).resolve().parents[1]
SMALL = {"widths": [8, 16, 24, 32, 48], "blocks": [0, 1, 1, 1, 1], "neck": 16}
EXT = NightRendering(p_night=1.0, extended=True)  # every crop at night, extended rendering
torch.set_num_threads(1)


def write_yolo(path: Path, rows: list[tuple[int, float, float, float, float]]) -> None:
    """A YOLO label file from (class, cx, cy, w, h) rows."""
    path.write_text("".join(f"{c} {a} {b} {w} {h}\n" for c, a, b, w, h in rows))


def test_read_yolo_boxes_maps_classes_and_pixels(tmp_path):
    """Pixel boxes in the hloc convention; 0,4 -> window, 5 door, 3 sign, 2 arch, 1 dropped."""
    p = tmp_path / "a.txt"
    rows = [(0, 0.5, 0.5, 0.2, 0.4), (1, 0.3, 0.3, 0.1, 0.1), (4, 0.25, 0.75, 0.1, 0.1),
            (5, 0.5, 0.9, 0.1, 0.2), (3, 0.1, 0.1, 0.2, 0.1), (2, 0.8, 0.8, 0.2, 0.2)]  # fmt: skip
    write_yolo(p, rows)
    boxes, cls = read_yolo_boxes(p, 200, 100)
    assert cls.tolist() == [0, 0, 1, 2, 3]
    np.testing.assert_allclose(boxes[0], [79.5, 29.5, 119.5, 69.5])
    write_yolo(p, [(0, 0.5, 1.7, 0.2, 0.4)])
    with pytest.raises(ValueError, match="a.txt"):
        read_yolo_boxes(p, 200, 100)
    p.write_text("0 0.5 x\n")
    with pytest.raises(ValueError, match="a.txt"):
        read_yolo_boxes(p, 200, 100)


def test_targets_per_class_and_masked_loss():
    """Each box's centre is 1 in its own class channel only; an unlabelled class gets no loss."""
    boxes = np.array([[10, 10, 40, 50], [60, 20, 100, 60]], np.float32)
    t = make_targets(boxes, 128, classes=np.array([0, 2]), n_classes=3)
    assert t["heat"].shape == (3, 32, 32)
    assert t["heat"][0].max() == 1 and t["heat"][2].max() == 1 and t["heat"][1].max() == 0
    cy, cx = int((60 + 20) / 2 / STRIDE), int((60 + 100) / 2 / STRIDE)
    assert t["heat"][2, cy, cx] > 0.9 and t["heat"][0, cy, cx] < 0.1
    single = make_targets(boxes, 128)
    np.testing.assert_array_equal(single["heat"], t["heat"].max(0))
    model = build_model({**SMALL, "n_classes": 3})
    img = np.zeros((256, 256, 3), np.uint8)
    s = Sample("x", img, boxes * 2, 1.0, np.array([0, 2]), (0, 1))
    batch = make_batch([s], 2, 128, np.random.default_rng(0), n_classes=3)
    assert batch["cmask"][:, :, 0, 0].tolist() == [[1, 1, 0], [1, 1, 0]]
    out = model(batch["image"]).detach().requires_grad_(True)
    loss_fn(out, batch)["total"].backward()
    assert out.grad[:, 2].abs().sum() == 0 and out.grad[:, 0].abs().sum() > 0


def test_lmf_share_sets_the_dataset_mix_of_a_batch():
    """--lmf-share: the first dataset gets that share of the crops whatever its image count."""
    img = np.zeros((64, 64, 3), np.uint8)
    box = np.array([[8, 8, 30, 40]], np.float32)
    lmf = [Sample(f"l{i}", img, box, 1.0, np.array([0]), (0, 1)) for i in range(2)]
    spb = [Sample(f"s{i}", img, box, 1.0, np.array([0]), (0, 1, 2, 3)) for i in range(8)]
    p = dataset_shares([2, 8], 0.8)
    np.testing.assert_allclose([p[:2].sum(), p.sum()], [0.8, 1.0])
    assert dataset_shares([2, 8], None) is None and dataset_shares([10], 0.8) is None
    with pytest.raises(ValueError, match="share"):
        dataset_shares([2, 8], 1.5)
    rng = np.random.default_rng(0)
    for share, sp in ((0.8, p), (0.2, None)):  # uniform over images: 2 of 10
        b = make_batch(lmf + spb, 400, 32, rng, n_classes=4, sample_p=sp)
        frac = float((b["cmask"][:, 2, 0, 0] == 0).float().mean())
        assert abs(frac - share) < 0.06, (share, frac)


def test_decode_and_per_class_nms_keep_overlapping_classes():
    """Peaks of two classes at one cell give two boxes; NMS keeps both (different classes)."""
    out = torch.full((6, 16, 16), -10.0)
    out[0, 5, 7] = out[1, 5, 7] = 5.0
    out[2:4] = np.log(3.0)
    out[4:6] = 0.0
    b, s, c = decode(out, 0.1, 10, with_classes=True)
    assert sorted(c.tolist()) == [0, 1] and torch.allclose(b[0], b[1])
    np.testing.assert_allclose(b[0].numpy(), [23.5, 15.5, 35.5, 27.5], atol=1e-5)

    class Fixed:
        classes = ("window", "door")
        score_threshold = 0.1

        def detect_single(self, image, scale, thr, with_classes=False):
            return b.numpy(), s.numpy(), c.numpy()

    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    boxes, scores, cls = detect(img, Fixed(), scales=(1.0,), return_classes=True)
    assert len(boxes) == 2 and sorted(cls.tolist()) == [0, 1]


def test_per_class_thresholds_filter_each_class_and_load_per_mode(tmp_path):
    """Each class keeps only its scores at or above its own calibrated threshold; an explicit
    threshold overrides them all; a checkpoint's per-class thresholds load for its mode."""
    rng = np.random.default_rng(1)
    x = np.arange(40, dtype=np.float32)[:, None] * 100  # far apart: NMS keeps all
    b = np.hstack([x, x * 0, x + 8, x * 0 + 8])
    s = rng.uniform(0.05, 0.95, 40).astype(np.float32)
    c = np.arange(40) % 2

    class Fixed:
        classes = ("window", "door")
        score_threshold = 0.3
        class_thresholds = (0.3, 0.7)

        def detect_single(self, image, scale, thr, with_classes=False):
            keep = s >= thr  # decode's own cut at the lowest threshold
            return b[keep], s[keep], c[keep]

    img = rng.integers(0, 255, (64, 64, 3), np.uint8)
    _, sc, cl = detect(img, Fixed(), scales=(1.0,), return_classes=True)
    want = (s >= np.where(c == 0, 0.3, 0.7)).sum()
    assert len(sc) == want and (sc[cl == 1] >= 0.7).all() and (sc[cl == 0] >= 0.3).all()
    assert ((s >= 0.3) & (s < 0.7) & (c == 1)).any()  # some door is really cut
    _, sc, _ = detect(img, Fixed(), scales=(1.0,), score_threshold=0.1, return_classes=True)
    assert len(sc) == (s >= 0.1).sum()

    path = tmp_path / "m.pt"
    save_checkpoint(path, build_model({**SMALL, "n_classes": 2}), {"steps": 0}, ["window", "door"])
    ck = torch.load(path, weights_only=False)
    ck["score_thresholds"] = {"plain": 0.25}
    ck["class_thresholds"] = {"plain": {"window": 0.25, "door": 0.6}}
    torch.save(ck, path)
    assert WindowDetector.from_file(path).class_thresholds == (0.25, 0.6)
    del ck["class_thresholds"]
    torch.save(ck, path)  # an older checkpoint: one threshold for every class
    assert WindowDetector.from_file(path).class_thresholds == (0.25, 0.25)


def test_calibration_gives_a_class_with_enough_val_boxes_its_own_threshold(tmp_path, monkeypatch):
    """``calibrate_sets``: windows get the windows' max-F threshold; doors get their own where
    val has enough door boxes (else the windows'); the detector loads both."""
    from ogul_hloc.detection import train as tr
    from ogul_hloc.detection.detector import WEIGHTS_PATH
    from ogul_hloc.detection.evaluate import choose_threshold

    root = tmp_path / "d"
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(2):
        img, boxes = render_facade(30 + i, (160, 220), rows=2, cols=3)
        h, w = img.shape[:2]
        rows = [(0 if k else 5, (b[0] + b[2] + 1) / 2 / w, (b[1] + b[3] + 1) / 2 / h,
                 (b[2] - b[0]) / w, (b[3] - b[1]) / h) for k, b in enumerate(boxes)]  # fmt: skip
        cv2.imwrite(str(root / "images" / f"img_{i}.jpg"), img[..., ::-1])
        write_yolo(root / "labels" / f"img_{i}.txt", rows)  # one box a door (YOLO 5)
    model, _ = initial_model(WEIGHTS_PATH, None, None, n_classes=2)
    weights = tmp_path / "m.pt"
    save_checkpoint(weights, model, {"steps": 0}, ["window", "door"])
    val = [(root, ["img_0", "img_1"], "yolo")]
    monkeypatch.setattr(tr, "MIN_CLASS_GT", 2)
    res = tr.calibrate_sets(weights, val, beta=4.0)
    det = WindowDetector.from_file(weights, flip_scales=())
    preds = {}
    for st in ("img_0", "img_1"):
        img = cv2.imread(str(root / "images" / f"{st}.jpg"))[..., ::-1]
        b, sc, c = detect(img, det, (1.0, 2.0), score_threshold=0.02, return_classes=True)
        preds[st] = (b[c == 1], sc[c == 1])
    gts = {}
    for st in ("img_0", "img_1"):
        img = cv2.imread(str(root / "images" / f"{st}.jpg"))
        bx, cl = read_yolo_boxes(root / "labels" / f"{st}.txt", img.shape[1], img.shape[0])
        gts[st] = bx[cl == 1]
    door = choose_threshold(preds, gts, beta=4.0)
    assert res["class_thresholds"] == {"window": res["score_threshold"], "door": door}
    assert det.class_thresholds == (res["score_threshold"], door)
    assert door != res["score_threshold"]  # the random door channel scores otherwise
    monkeypatch.setattr(tr, "MIN_CLASS_GT", 3)  # 2 door boxes are too few
    res = tr.calibrate_sets(weights, val, beta=4.0)
    assert res["class_thresholds"]["door"] == res["score_threshold"]


def test_warm_start_keeps_the_window_detector(tmp_path):
    """A 4-class model warm-started from single-class weights gives the same window heat and
    box channels; a single-class checkpoint (no ``classes`` key) still loads as one class."""
    single = tmp_path / "single.pt"
    save_checkpoint(single, build_model(SMALL), {"steps": 1})
    assert "classes" not in torch.load(single, weights_only=False)
    assert WindowDetector.from_file(single).classes == ("window",)
    model, meta = initial_model(single, None, None, n_classes=4)
    ref, _ = initial_model(single, None, None, n_classes=1)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        a, r = model.eval()(x), ref.eval()(x)
    assert a.shape[1] == 8 and r.shape[1] == 5
    torch.testing.assert_close(a[:, 0], r[:, 0])
    torch.testing.assert_close(a[:, 4:], r[:, 1:])
    assert meta["init"] == str(single)
    save_checkpoint(tmp_path / "m.pt", model, {"steps": 0}, ["window", "door", "sign", "arch"])
    ck = torch.load(tmp_path / "m.pt", weights_only=False)
    assert ck["classes"] == ["window", "door", "sign", "arch"] and ck["config"]["n_classes"] == 4
    det = WindowDetector.from_file(tmp_path / "m.pt")
    assert det.classes == ("window", "door", "sign", "arch")


def tiny_facades() -> list[Sample]:
    """Two rendered facades of windows, a door and a sign (the tiny training runs' data)."""
    samples = []
    for i in range(2):
        img, bx = render_facade(i, (160, 200), rows=2, cols=3)
        samples.append(Sample(f"f{i}", img, bx, 1.0, np.array([0, 1, 2, 0, 0, 0]), (0, 1, 2)))
    return samples


def test_resume_continues_exactly(tmp_path):
    """2 steps, then resume for 2 more, equals 4 steps in one run (model, EMA, optimiser, RNG,
    and the night rendering, which the resumes take from the state: they give none)."""
    samples = tiny_facades()
    cls = ["window", "door", "sign"]
    kw = dict(batch=2, crop=96, config=SMALL, classes=cls)
    night = NightRendering(extended=True)
    train(samples, tmp_path / "a.pt", max_steps=4, night=night, **kw)
    train(samples, tmp_path / "b.pt", max_steps=4, deadline=0.0, night=night, **kw)  # stops at once
    assert torch.load(resume_path(tmp_path / "b.pt"), weights_only=False)["step"] == 0
    res = resume_path(tmp_path / "b.pt")
    train(samples, tmp_path / "b.pt", resume=res, stop_step=2, **kw)
    st = torch.load(res, weights_only=False)
    assert (
        st["step"] == 2 and not torch.load(tmp_path / "b.pt", weights_only=False)["meta"]["final"]
    )
    train(samples, tmp_path / "b.pt", resume=res, **kw)
    a = torch.load(resume_path(tmp_path / "a.pt"), weights_only=False)
    b = torch.load(resume_path(tmp_path / "b.pt"), weights_only=False)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k])
        torch.testing.assert_close(a["ema"][k], b["ema"][k])
    ck = torch.load(tmp_path / "b.pt", weights_only=False)
    assert ck["classes"] == cls and ck["meta"]["final"] and ck["meta"]["extended_night"]


def test_night_rendering_options_are_checked():
    """The sub-renderings need the extended rendering; the night share lies in [0, 1]."""
    assert NightRendering() == NightRendering(0.5, False, False, False, False, False)
    NightRendering(1.0, True, shop_fronts=True, low_light=True, floodlit=True, projection=True)
    for sub in ("shop_fronts", "low_light", "floodlit", "projection"):
        with pytest.raises(ValueError, match=f"{sub} .*need.* extended"):
            NightRendering(**{sub: True})
    for p in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="p_night must lie in"):
            NightRendering(p_night=p)
    with pytest.raises(AttributeError):  # frozen
        NightRendering().extended = True


def test_equal_night_options_and_seed_give_identical_batches_and_each_option_counts():
    """Same seed and options: bit-identical batches; each option changes them."""
    boxes = np.array([[x, y, x + 20, y + 30] for y in (40, 90) for x in (30, 70, 110)], np.float32)
    classes = np.array([0, 0, 0, 0, 1, 2])
    day = np.full((160, 160, 3), 150, np.uint8)
    day[::7] = 60  # some texture for the lights to act on
    s = Sample("x", day, boxes, 1.0, classes, (0, 1, 2, 3))

    def batch(night: NightRendering | None) -> torch.Tensor:
        return make_batch([s], 8, 96, np.random.default_rng(5), 4, night=night)["image"]

    base = NightRendering(p_night=1.0, extended=True)
    assert torch.equal(batch(None), batch(NightRendering()))
    assert torch.equal(batch(base), batch(NightRendering(p_night=1.0, extended=True)))
    others = [NightRendering(), NightRendering(p_night=0.0), NightRendering(p_night=1.0)] + [
        NightRendering(p_night=1.0, extended=True, **{sub: True})
        for sub in ("shop_fronts", "low_light", "floodlit", "projection")
    ]
    for night in others:
        assert not torch.equal(batch(base), batch(night)), night


def test_resume_restores_the_stored_night_options_and_refuses_others(tmp_path):
    """The resume state stores the night options: a resume that gives none takes them, one
    that gives others is refused naming the file and the fields, a state written before they
    were stored takes the given ones with a warning."""
    samples = tiny_facades()
    kw = dict(batch=2, crop=96, config=SMALL, classes=["window", "door", "sign"], max_steps=2)
    night = NightRendering(p_night=0.7, extended=True, floodlit=True)
    train(samples, tmp_path / "a.pt", deadline=0.0, night=night, **kw)  # a state at step 0
    res = resume_path(tmp_path / "a.pt")
    assert torch.load(res, weights_only=False)["night"] == {
        "p_night": 0.7, "extended": True, "shop_fronts": False, "low_light": False,
        "floodlit": True, "projection": False}  # fmt: skip
    with pytest.raises(InputError) as e:
        train(samples, tmp_path / "a.pt", resume=res, night=NightRendering(extended=True), **kw)
    msg = str(e.value)
    assert str(res) in msg and "p_night" in msg and "floodlit" in msg and "\n" not in msg
    assert "low_light" not in msg and torch.load(res, weights_only=False)["step"] == 0
    train(samples, tmp_path / "a.pt", resume=res, night=night, stop_step=1, **kw)  # the same
    train(samples, tmp_path / "a.pt", resume=res, **kw)  # none given: the stored ones
    meta = torch.load(tmp_path / "a.pt", weights_only=False)["meta"]
    assert meta["steps"] == 2 and meta["final"]
    assert (meta["p_night"], meta["extended_night"], meta["floodlit"]) == (0.7, True, True)
    assert not meta["shop_fronts"] and not meta["low_light"]
    assert torch.load(res, weights_only=False)["night"]["p_night"] == 0.7
    # a state from before (at step 1): the given options, unchecked, and a warning
    train(samples, tmp_path / "b.pt", night=night, stop_step=1, **kw)
    old = torch.load(resume_path(tmp_path / "b.pt"), weights_only=False)
    del old["night"]
    torch.save(old, tmp_path / "old.resume.pt")
    seen = []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(record.getMessage())
    logger.addHandler(handler)
    try:
        given = NightRendering(p_night=0.2)
        train(samples, tmp_path / "b.pt", resume=tmp_path / "old.resume.pt", night=given, **kw)
    finally:
        logger.removeHandler(handler)
    assert any("old.resume.pt" in m and "unchecked" in m for m in seen)
    meta = torch.load(tmp_path / "b.pt", weights_only=False)["meta"]
    assert meta["steps"] == 2 and meta["p_night"] == 0.2 and not meta["extended_night"]
    assert resumed_night(res, night, None) == night == resumed_night(res, night, night)


def test_extended_night_reflection_and_lit_signs():
    """Water mirrors the facade below the horizon (boxes there are dropped); signs light up."""
    img = np.full((100, 80, 3), 0.2, np.float32)
    img[10:20, 30:50] = 1.0
    out, yh = water_reflection(img, np.random.default_rng(3))
    mirror = int(round(2 * yh - 15))
    if 0 <= mirror < 100:
        assert out[mirror, 35:45].mean() > out[mirror, :10].mean() + 0.1
    assert np.all(out[: int(yh)] == img[: int(yh)])
    boxes = np.array([[30, 10, 50, 20], [5, 60, 25, 70]], np.float32)
    base = np.full((100, 80, 3), 0.5, np.float32)
    for seed in range(20):
        o, keep = night_augment_extended(base, boxes, np.array([2, 0]), np.random.default_rng(seed))
        assert o.dtype == np.float32 and o.min() >= 0 and o.max() <= 1 and keep.shape == (2,)
    lit = [night_augment_extended(base, boxes[:1], np.array([2]), np.random.default_rng(s))[0]
           for s in range(20)]  # fmt: skip
    brighter = [o[12:18, 32:48].mean() > o[40:50, 60:75].mean() + 0.1 for o in lit]
    assert sum(brighter) >= 10


def test_extended_night_darkens_unlit_windows_only():
    """Dark unlit windows: glass well below the wall's level, often; signs never."""
    base = np.full((120, 160, 3), 0.5, np.float32)
    boxes = np.array([[20, 20, 40, 50], [60, 20, 80, 50], [100, 20, 120, 50], [60, 80, 100, 95]])
    classes = np.array([0, 0, 0, 2])
    dark_win, dark_sign = 0, 0
    for seed in range(30):
        o, keep = night_augment_extended(base, boxes, classes, np.random.default_rng(seed))
        wall = np.median(o[: int(o.shape[0] * 0.5)].mean(2))  # above any water
        for b, c, k in zip(boxes, classes, keep):
            inside = o[b[1] + 2 : b[3] - 2, b[0] + 2 : b[2] - 2].mean()
            if k and inside < 0.7 * wall:
                dark_win, dark_sign = dark_win + (c == 0), dark_sign + (c == 2)
    assert dark_win >= 15 and dark_sign == 0


def test_lamp_row_and_wall_projection():
    """Lamps: bright cores at the returned centres, nothing far from them; a projection lights
    the wall by its albedo (black stays black) and never darkens."""
    black = np.zeros((200, 300, 3), np.float32)
    yy, xx = np.mgrid[0:200, 0:300]
    for seed in range(5):
        out, pts = lamp_row(black, np.random.default_rng(seed))
        assert len(pts) >= 3 and out.min() >= 0
        for x, y in pts:
            if 0 <= round(x) < 300 and 0 <= round(y) < 200:
                assert out[round(y), round(x), 0] > 0.7
        d = np.min([np.hypot(xx - x, yy - y) for x, y in pts], axis=0)
        assert out[d > 160].max(initial=0) < 0.02
    albedo = np.zeros((100, 160, 3), np.float32)
    albedo[:, 80:] = 0.4
    night = albedo * 0.1
    lit = 0
    for seed in range(10):
        out = wall_projection(night, albedo, np.random.default_rng(seed))
        assert np.all(out[:, :80] == night[:, :80]) and np.all(out >= night)
        lit += (out[:, 80:] - night[:, 80:]).max() > 0.05
    assert lit >= 5


def test_lit_shop_fronts_light_the_ground_floor_and_spill_below():
    """Shop fronts: only the lowest storey's windows; bright display light and a glow below."""
    boxes = np.array([[20, 20, 50, 50], [70, 20, 100, 50], [20, 90, 50, 130], [70, 92, 100, 128],
                      [110, 100, 140, 115]], np.float32)  # fmt: skip
    classes = np.array([0, 0, 0, 0, 2])
    assert ground_floor(boxes, classes).tolist() == [False, False, True, True, False]
    day = np.full((160, 160, 3), 0.5, np.float32)
    night = day * 0.1
    which = ground_floor(boxes, classes)
    out = lit_shop_fronts(night, day, boxes, which, np.random.default_rng(0))
    assert out[95:125, 25:45].mean() > 0.4 and out[25:45, 25:45].max() == night.max()
    below, further = out[133:138, 25:45].mean(), out[155:160, 25:45].mean()
    assert below > night.mean() + 0.1 and further == pytest.approx(night.mean())
    assert np.all(out[:, 145:] == night[:, 145:])  # nothing beside the shops
    s = Sample("x", (day * 255).astype(np.uint8), boxes, 1.0, classes, (0, 1, 2, 3))
    a = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=EXT)
    night = NightRendering(p_night=1.0, extended=True, shop_fronts=True)
    b = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=night)
    assert not torch.equal(a["image"], b["image"])  # the option reaches the batches


def test_low_light_capture_lifts_a_dark_image_and_adds_noise_that_grows_with_the_gain():
    """A dark flat image comes back brighter and grainier; a darker one gets more gain, hence
    more noise relative to its level; the structure of the scene survives."""
    yy, xx = np.mgrid[0:128, 0:128]
    scene = np.where(((xx // 16) + (yy // 16)) % 2 == 0, 0.04, 0.02)[..., None].repeat(3, 2)
    scene = scene.astype(np.float32)
    for seed in range(4):
        out = low_light_capture(scene, np.random.default_rng(seed))
        assert out.shape == scene.shape and out.dtype == np.float32
        assert 0 <= out.min() and out.max() <= 1 and out.mean() > 2 * scene.mean()
        dark, bright = out[scene[..., 0] < 0.03], out[scene[..., 0] > 0.03]
        assert bright.mean() > dark.mean() + 0.02  # the checkerboard is still there
    rel = []
    for level in (0.01, 0.08):
        out = low_light_capture(np.full((128, 128, 3), level, np.float32), np.random.default_rng(0))
        rel.append(out.std() / out.mean())
    assert rel[0] > rel[1]
    s = Sample("x", (scene * 255 * 10).astype(np.uint8), np.zeros((0, 4), np.float32), 1.0,
               np.zeros(0, np.int64), (0, 1, 2, 3))  # fmt: skip
    a = make_batch([s], 8, 64, np.random.default_rng(1), 4, night=EXT)
    night = NightRendering(p_night=1.0, extended=True, low_light=True)
    b = make_batch([s], 8, 64, np.random.default_rng(1), 4, night=night)
    assert not torch.equal(a["image"], b["image"])  # the option reaches the batches


def test_floodlit_facade_lights_the_wall_around_the_boxes_and_not_the_glass():
    """The wall between the windows takes the floodlight, the glass stays dark, the sky above
    and beside the facade stays as it was; with fewer than 3 boxes nothing changes."""
    day = np.full((200, 200, 3), 0.6, np.float32)
    night = day * 0.05
    boxes = np.array(
        [[x, y, x + 20, y + 30] for y in (80, 130) for x in (60, 100, 140)], np.float32
    )
    classes = np.zeros(6, np.int64)
    for seed in range(5):
        out = floodlit_facade(night, day, boxes, classes, np.random.default_rng(seed))
        wall, glass = out[115:125, 60:160].mean(), out[85:105, 105:115].mean()
        assert wall > 0.15 and glass < 0.5 * wall and np.all(out >= night)
        assert np.allclose(out[:20], night[:20]) and np.allclose(out[:, :15], night[:, :15])
    two = floodlit_facade(night, day, boxes[:2], classes[:2], np.random.default_rng(0))
    assert np.array_equal(two, night)
    s = Sample("x", (day * 255).astype(np.uint8), boxes, 1.0, classes, (0, 1, 2, 3))
    a = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=EXT)
    night = NightRendering(p_night=1.0, extended=True, floodlit=True)
    b = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=night)
    assert not torch.equal(a["image"], b["image"])  # the option reaches the batches


def test_projection_mapping_covers_the_facade_and_keeps_its_albedo():
    """Patterns land on the hull of the boxes (the sky beside it stays as it was), they are
    brighter than the night they cover, and under them dark glass stays darker than the wall;
    with fewer than 3 boxes the whole crop is projected on."""
    day = np.full((200, 200, 3), 0.7, np.float32)
    boxes = np.array(
        [[x, y, x + 20, y + 30] for y in (80, 130) for x in (60, 100, 140)], np.float32
    )
    for b in boxes.astype(int):
        day[b[1] : b[3], b[0] : b[2]] = 0.1  # dark glass
    night = day * 0.05
    glass = np.zeros((200, 200), bool)
    for b in boxes.astype(int):
        glass[b[1] : b[3], b[0] : b[2]] = True
    facade = np.zeros((200, 200), bool)
    facade[80:160, 60:160] = True
    for seed in range(5):
        out = projection_mapping(night, day, boxes, np.random.default_rng(seed))
        assert np.allclose(out[:, :10], night[:, :10]) and np.allclose(out[:15], night[:15])
        assert out[facade].mean() > 4 * night[facade].mean()
        # the same light on glass and wall: the glass reflects less of it
        assert out[glass].mean() < 0.8 * out[facade & ~glass].mean()
    few = projection_mapping(night, day, boxes[:2], np.random.default_rng(0))
    assert np.abs(few[:, :10] - night[:, :10]).max() > 0.05  # the whole crop
    s = Sample("x", (day * 255).astype(np.uint8), boxes, 1.0, np.zeros(6, np.int64), (0, 1))
    a = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=EXT)
    night_opt = NightRendering(p_night=1.0, extended=True, projection=True)
    b = make_batch([s], 8, 128, np.random.default_rng(1), 4, night=night_opt)
    assert not torch.equal(a["image"], b["image"])  # the option reaches the batches


def test_facade_precision_counts_only_detections_on_facades(tmp_path):
    """A false positive off the facade hull lowers precision50 but not facade precision."""
    p = tmp_path / "a.txt"
    write_yolo(p, [(0, 0.25, 0.25, 0.1, 0.1), (0, 0.45, 0.45, 0.1, 0.1)])
    gt_b, gt_c = read_yolo_boxes(p, 100, 100)
    mask = facade_mask(p, "yolo", gt_b, (100, 100))
    assert mask[35, 35] and not mask[90, 10]
    pred = (np.vstack([gt_b, [[5, 85, 15, 95]]]), np.array([0.9, 0.8, 0.7]), np.zeros(3, int))
    m = _class_metrics({"a": pred}, {"a": (gt_b, gt_c)}, {"a": mask}, 0, 0.5)
    assert m["precision50"] == pytest.approx(2 / 3) and m["facade_precision50"] == 1.0
    assert m["recall50"] == 1.0 and m["ap50"] == pytest.approx(1.0)


def yolo_folder(root: Path) -> None:
    """Rendered facades in YOLO layout: windows (class 0) and a cantilever (class 1)."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(2):
        img, boxes = render_facade(20 + i, (160, 220), rows=2, cols=3)
        h, w = img.shape[:2]
        rows = [(0, (b[0] + b[2] + 1) / 2 / w, (b[1] + b[3] + 1) / 2 / h,
                 (b[2] - b[0]) / w, (b[3] - b[1]) / h) for b in boxes]  # fmt: skip
        rows.append((1, 0.5, 0.05, 0.9, 0.05))
        cv2.imwrite(str(root / "images" / f"img_{i}.jpg"), img[..., ::-1])
        write_yolo(root / "labels" / f"img_{i}.txt", rows)


@pytest.mark.slow
def test_benchmark_detection_cli_yolo(tmp_path, capsys):
    """`ogul benchmark detection --format yolo` reports per-class AP50/AP75/recall by day and
    rendered night; a malformed label file is a one-line error naming it, exit status 2."""
    yolo_folder(tmp_path / "d")
    d = tmp_path / "d"
    args = ["benchmark", "detection", "--images", str(d / "images"), "--labels",
            str(d / "labels"), "--format", "yolo", "--detectors", "windownet",
            "--out", str(tmp_path / "r.json")]  # fmt: skip
    r = run_ogul(*args, timeout=300)
    assert r.returncode == 0, r.stderr
    e = json.loads((tmp_path / "r.json").read_text())["detectors"]["windownet"]
    for part in ("day", "night_render"):
        w = e[part]["window"]
        assert w["n_gt"] == 12 and w["n_images"] == 2
        assert set(w) >= {"ap50", "ap75", "recall50", "facade_precision50"}
        assert w["ap75"] <= w["ap50"] and 0 <= w["recall50"] <= 1
    assert e["day"]["window"]["recall50"] >= 0.5
    assert "AP75" in r.stdout and "night_render" in r.stdout
    (tmp_path / "d" / "labels" / "img_1.txt").write_text("0 0.5 0.5 nan-ish\n")
    from ogul_hloc.cli import main

    assert main(args) == 2
    err = capsys.readouterr().err
    assert "img_1.txt" in err and len(err.strip().splitlines()) == 1


def test_pairs_keep_stems_with_dots(tmp_path):
    """Split names are stems that may contain dots (LabelMeFacade 'img-10.21op3-p-016t000')."""
    from ogul_hloc.benchmarks.detection import _pairs

    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    for stem in ("img-10.21op3-p-016t000", "plain"):
        (tmp_path / "images" / f"{stem}.jpg").write_bytes(b"x")
        write_yolo(tmp_path / "labels" / f"{stem}.txt", [(0, 0.5, 0.5, 0.1, 0.1)])
    stems = ["img-10.21op3-p-016t000", "plain.jpg"]
    got = _pairs(tmp_path / "images", tmp_path / "labels", None, "yolo", stems)
    assert [n for n, _ in got] == ["img-10.21op3-p-016t000.jpg", "plain.jpg"]


def _dark_windows(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A stand-in teacher: each dark blob of a [0, 1] crop is a window, scored by its darkness."""
    grey = img.mean(2)
    n, lab, st, _ = cv2.connectedComponentsWithStats((grey < 0.5).astype(np.uint8))
    boxes = np.array(
        [[x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5] for x, y, w, h, a in st[1:] if a >= 20],
        np.float32,
    ).reshape(-1, 4)
    scores = [1.0 - grey[lab == i].mean() for i in range(1, n) if st[i, 4] >= 20]
    return boxes, np.array(scores, np.float32)


def test_pseudo_labels_add_a_teachers_windows_to_incomplete_crops_only(tmp_path):
    """Three windows, one labelled: the teacher adds the two unlabelled dark ones (not the
    labelled one, not the faint one below its threshold) to an incomplete crop's targets, by day
    and by night; a complete crop, and the crop images, stay as they were."""
    img = np.full((96, 96, 3), 200, np.uint8)
    wins = [(10, 10), (40, 10), (70, 10)]
    for x, y in wins:
        img[y : y + 30, x : x + 16] = 20
    img[60:90, 40:56] = 110  # faint: score 0.57 < 0.7
    gt = np.array([[9.5, 9.5, 25.5, 39.5]], np.float32)
    pseudo = PseudoLabels(_dark_windows, threshold=0.7)
    extra = pseudo.extra(img.astype(np.float32) / 255, gt)
    assert sorted(np.round(extra[:, 0]).tolist()) == [40, 70] and len(extra) == 2
    lmf = Sample("lmf", img, gt, 1.0, np.zeros(1, np.int64), (0,), complete=False)
    spb = Sample("spb", img, gt, 1.0, np.zeros(1, np.int64), (0,), complete=True)
    for night in (NightRendering(p_night=0.0), NightRendering(p_night=1.0, extended=True)):

        def batch(s: Sample, p: PseudoLabels | None, night: NightRendering = night) -> dict:
            return make_batch([s], 6, 96, np.random.default_rng(2), 1, night=night, pseudo=p)

        def peaks(b: dict) -> int:
            return int((b["heat"] >= 1.0).sum())

        plain, with_pseudo = batch(lmf, None), batch(lmf, pseudo)
        assert peaks(with_pseudo) > peaks(plain) and peaks(plain) >= 1
        assert peaks(batch(spb, pseudo)) == peaks(batch(spb, None)) == peaks(plain)
        if night.p_night == 0.0:  # the night rendering lights the labelled windows, so only
            assert torch.equal(with_pseudo["image"], plain["image"])  # by day are crops equal
    # a checkpoint as the teacher: its calibrated threshold, stored in the run's state
    model = build_model(SMALL)
    save_checkpoint(tmp_path / "t.pt", model, {"steps": 0}, ["window"])
    teacher = PseudoLabels.from_file(tmp_path / "t.pt")
    boxes, scores = teacher.detect(img.astype(np.float32) / 255)
    assert boxes.shape[1:] == (4,) and (scores >= teacher.threshold).all()
    train([lmf], tmp_path / "s.pt", max_steps=1, batch=2, crop=96, config=SMALL,
          teacher=tmp_path / "t.pt", pseudo_threshold=0.9)  # fmt: skip
    st = torch.load(resume_path(tmp_path / "s.pt"), weights_only=False)
    assert st["pseudo"] == {"teacher": str(tmp_path / "t.pt"), "threshold": 0.9}
    # a resume keeps its state's teacher: none stays none, another one given is not taken
    train([lmf], tmp_path / "n.pt", max_steps=2, stop_step=1, batch=2, crop=96, config=SMALL)
    for out, want in (("n.pt", None), ("s.pt", st["pseudo"])):
        res = resume_path(tmp_path / out)
        train([lmf], tmp_path / out, resume=res, batch=2, crop=96, teacher=tmp_path / "t.pt")
        assert torch.load(res, weights_only=False)["pseudo"] == want


def test_frozen_aliked_trains_its_head_only_and_loads_as_a_detector(tmp_path, shared):
    """A detector on ALIKED's frozen blocks: two training steps change its neck and head and
    leave every backbone tensor (weights and batch-norm statistics) equal to ALIKED's file; its
    checkpoint loads as a detector whose output map is the trained model's (fp16 weights)."""
    from ogul_hloc.detection.model import FrozenAlikedNet

    w = shared("weights", "aliked", "aliked-n16.pth")
    cfg = {"arch": "aliked-frozen", "model_name": "aliked-n16", "neck": 16}
    fresh, meta = initial_model(None, cfg, None, backbone_weights=w)
    assert isinstance(fresh, FrozenAlikedNet) and meta["backbone_weights"] == str(w)
    out = tmp_path / "fz.pt"
    train(tiny_facades(), out, max_steps=2, batch=2, crop=96, config=cfg, backbone_weights=w)
    state = torch.load(resume_path(out), weights_only=False)
    ref = torch.load(w, weights_only=True)
    blocks = {k: v for k, v in ref.items() if k.split(".")[0] in FrozenAlikedNet.BLOCKS}
    assert blocks and all(
        torch.equal(state["model"][f"backbone.{k}"], v) for k, v in blocks.items()
    )
    start = fresh.state_dict()
    moved = [k for k in start if not k.startswith("backbone.") and start[k].is_floating_point()
             and not torch.equal(start[k], state["model"][k])]  # fmt: skip
    assert any(k.startswith("head.") for k in moved) and any(
        k.startswith("lateral.") for k in moved
    )
    det = WindowDetector.from_file(out)
    assert isinstance(det.model, FrozenAlikedNet) and not det.model.backbone.training
    model = build_model(torch.load(out, weights_only=False)["config"])
    sd = torch.load(out, weights_only=False)["state_dict"]
    model.load_state_dict({k: v.float() for k, v in sd.items()})
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        torch.testing.assert_close(det.model(x), model.eval()(x), atol=1e-4, rtol=1e-4)
    img, _ = render_facade(0, (160, 200), rows=2, cols=3)
    boxes, scores = detect(img, det, scales=(1.0,), score_threshold=0.0)
    assert len(boxes) == len(scores) > 0 and np.isfinite(np.asarray(boxes)).all()
