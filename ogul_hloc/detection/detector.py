"""Window detection API: `detect(image, detector, scales)` for the learned WindowNet and MSER.

Scales are relative to the detector's base resolution (`base_size`, longer image side in
pixels, 512 by default: the resolution of LabelMeFacade the detectors were tuned on): scale
×1 runs the image resized to a 512-px longer side, ×2 to 1024 px. Boxes are returned in the
input image's pixels (hloc convention, centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .. import logger
from ..utils.device import resolve_device
from ..utils.image import as_rgb, resize_to, unscale_boxes
from .model import build_model, decode, fuse_batchnorm
from .mser import MserDetector

WEIGHTS_PATH = Path(__file__).resolve().parents[1] / "weights" / "windownet.pt"
DEFAULT_WINDOWNET_THRESHOLD = 0.2  # used only if a checkpoint carries no calibrated threshold
MIN_SIDE = 16  # images smaller than this (after resizing) give no detections
MAP_STEP = 1.0 / 1024  # the network's output map is rounded to this before decoding


def rounded_map(out: torch.Tensor) -> torch.Tensor:
    """The output map rounded to ``MAP_STEP``, so that its last float bits, which move with
    torch's thread count, move no peak, score threshold or NMS decision (same boxes always)."""
    return torch.round(out.double() / MAP_STEP).mul_(MAP_STEP).float()


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float = 0.5) -> np.ndarray:
    """Greedy non-maximum suppression; returns kept indices sorted by decreasing score."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="stable")
    x0, y0, x1, y1 = boxes[order].astype(np.float32).T
    iw = np.minimum(x1[:, None], x1[None]) - np.maximum(x0[:, None], x0[None])
    ih = np.minimum(y1[:, None], y1[None]) - np.maximum(y0[:, None], y0[None])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    area = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    iou = inter / np.maximum(area[:, None] + area[None] - inter, 1e-12)
    over = np.triu(iou > iou_thr, 1)  # over[i, j]: higher-ranked i overlaps lower-ranked j
    removed = np.zeros(len(order), bool)
    for i in range(len(order)):  # one vector op per surviving box
        if not removed[i]:
            removed |= over[i]
    return order[~removed]


def inference_mode(flip_scales: tuple[float, ...] | list[float]) -> str:
    """Name of an inference mode in a checkpoint's thresholds: 'plain' or 'mirror@2' etc."""
    if not flip_scales:
        return "plain"
    return "mirror@" + ",".join(f"{float(f):g}" for f in flip_scales)


def mirror_output(out: torch.Tensor) -> torch.Tensor:
    """Map a (C+4, h, w) WindowNet output of the mirrored input back onto the input's grid."""
    out = out.flip(-1).clone()
    out[-2] = -out[-2]  # the x offset changes sign; the padded width is a multiple of the stride
    return out


class WindowDetector:
    """The learned WindowNet detector (CenterNet-style, stride 4), on ``device`` (None: CUDA
    when available); the decoded boxes come back to the CPU."""

    name = "windownet"

    def __init__(
        self,
        model: torch.nn.Module,
        score_threshold: float = DEFAULT_WINDOWNET_THRESHOLD,
        base_size: int | None = 512,
        meta: dict | None = None,
        flip_scales: tuple[float, ...] = (),
        device: str | torch.device | None = None,
        classes: tuple[str, ...] = ("window",),
        class_thresholds: dict[str, float] | None = None,
    ):
        self.device = resolve_device(device)
        self.classes = tuple(classes)  # names of the heatmap channels (BOX_CLASSES order)
        self.model = model.eval().to(self.device)
        self.score_threshold = float(score_threshold)
        # per class, its own calibrated operating threshold (a class not named: score_threshold)
        ct = class_thresholds or {}
        self.class_thresholds = tuple(float(ct.get(c, score_threshold)) for c in self.classes)
        self.base_size = base_size
        self.meta = meta or {}
        # scales at which the mirrored image is run too and the two outputs are averaged
        self.flip_scales = tuple(float(f) for f in flip_scales)

    @classmethod
    def from_file(
        cls,
        path: Path | str,
        base_size: int | None = 512,
        flip_scales: tuple | None = None,
        device: str | torch.device | None = None,
    ) -> WindowDetector:
        """Load a checkpoint written by `ogul_hloc.detection.train` (flip_scales None: its own)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"window detector weights not found: {path}")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
            model = build_model(ckpt.get("config"))
            model.load_state_dict({k: v.float() for k, v in ckpt["state_dict"].items()})
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"cannot load window detector weights {path}: {e}") from e
        thr = ckpt.get("score_threshold", DEFAULT_WINDOWNET_THRESHOLD)
        if flip_scales is None:
            flip_scales = tuple(ckpt.get("flip_scales", ()))
        # each inference mode has its own calibrated threshold (older checkpoints: one)
        mode = inference_mode(flip_scales)
        thresholds = ckpt.get("score_thresholds", {})
        if mode in thresholds:
            thr = thresholds[mode]
        elif tuple(flip_scales) != tuple(ckpt.get("flip_scales", ())):
            logger.warning(f"{path}: no threshold calibrated for {mode}; using {thr:.3f}")
        model = fuse_batchnorm(model.eval())
        classes = tuple(ckpt.get("classes", ("window",)))
        per_class = ckpt.get("class_thresholds", {}).get(mode)
        if per_class is not None and "window" in per_class:
            per_class = {**per_class, "window": thr}  # windows: the mode's own threshold
        return cls(
            model, thr, base_size, ckpt.get("meta", {}), flip_scales, device, classes, per_class
        )

    @torch.no_grad()
    def detect_single(
        self, image: np.ndarray, scale: float, min_score: float, with_classes: bool = False
    ) -> tuple[np.ndarray, ...]:
        """Detections of one scale in input-image pixels (before cross-scale NMS); with
        ``with_classes`` the class indices (into ``self.classes``) come third."""
        h, w = image.shape[:2]
        long_side = None if self.base_size is None else self.base_size * scale
        if self.base_size is None and scale != 1.0:
            long_side = max(h, w) * scale
        img, _ = resize_to(image, long_side)
        ih, iw = img.shape[:2]
        if min(ih, iw) < MIN_SIDE:
            empty = np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
            return (*empty, np.zeros(0, np.int64)) if with_classes else empty
        fx, fy = iw / w, ih / h
        ph, pw = -ih % 32, -iw % 32
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0
        x = torch.nn.functional.pad(x, (0, pw, 0, ph)).to(self.device)
        out = self.model(x[None])[0]
        if scale in self.flip_scales:
            out = (out + mirror_output(self.model(x.flip(-1)[None])[0])) / 2
        boxes, scores, cls = decode(
            rounded_map(out), score_threshold=min_score, topk=1000, with_classes=True
        )
        boxes, scores, cls = boxes.cpu(), scores.cpu(), cls.cpu().numpy()
        boxes = unscale_boxes(boxes.numpy(), fx, fy)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(-0.5, w - 0.5)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(-0.5, h - 0.5)
        ok = ((boxes[:, 2] - boxes[:, 0]) >= 1) & ((boxes[:, 3] - boxes[:, 1]) >= 1)
        scores = scores.numpy().astype(np.float32)
        if with_classes:
            return boxes[ok], scores[ok], cls[ok]
        return boxes[ok], scores[ok]


def detect(
    image_rgb_uint8: np.ndarray,
    detector: WindowDetector | MserDetector | str,
    scales: tuple[float, ...] = (1.0, 2.0),
    score_threshold: float | None = None,
    nms_iou: float = 0.5,
    return_classes: bool = False,
) -> tuple[np.ndarray, ...]:
    """Detect windows at several scales, merge with NMS; boxes (M,4) xyxy f32, scores (M,) f32.

    `detector` is a detector object or a registry name ('windownet', 'mser');
    `score_threshold` None uses the detector's calibrated operating thresholds (one per class
    where calibrated so). NMS runs per class; ``return_classes`` adds the class index (M,)
    int64 into ``detector.classes`` (0 for single-class detectors).
    """
    if isinstance(detector, str):
        detector = get_detector(detector)
    image = as_rgb(image_rgb_uint8)
    thr = detector.score_threshold if score_threshold is None else float(score_threshold)
    per_class = getattr(detector, "class_thresholds", None) if score_threshold is None else None
    if per_class:
        thr = min(per_class)
    empty = np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    if return_classes:
        empty = (*empty, np.zeros(0, np.int64))
    if min(image.shape[:2]) < 2 or image.max() == image.min():
        return empty  # blank / degenerate image
    multi = len(getattr(detector, "classes", ("window",))) > 1
    all_b, all_s, all_c = [], [], []
    for s in scales:
        if multi:
            b, sc, c = detector.detect_single(image, float(s), thr, with_classes=True)
        else:
            b, sc = detector.detect_single(image, float(s), thr)
            c = np.zeros(len(sc), np.int64)
        all_b.append(b)
        all_s.append(sc)
        all_c.append(c)
    boxes = np.concatenate(all_b).astype(np.float32).reshape(-1, 4)
    scores = np.concatenate(all_s).astype(np.float32)
    cls = np.concatenate(all_c).astype(np.int64)
    if per_class:
        ok = scores >= np.asarray(per_class, np.float32)[cls]
        boxes, scores, cls = boxes[ok], scores[ok], cls[ok]
    if len(boxes) == 0:
        return empty
    # per-class NMS: shift each class's boxes far apart so they never overlap
    shift = (cls * (4.0 * float(max(image.shape[:2])) + 16.0))[:, None]
    keep = nms(boxes + shift, scores, nms_iou)
    if return_classes:
        return boxes[keep], scores[keep], cls[keep]
    return boxes[keep], scores[keep]


@lru_cache(maxsize=4)
def _load_cached(
    path: str, base_size: int | None, flip_scales: tuple | None, device: str
) -> WindowDetector:
    return WindowDetector.from_file(path, base_size, flip_scales, device)


def load_window_detector(
    path: Path | str | None = None,
    base_size: int | None = 512,
    flip_scales: list[float] | tuple[float, ...] | None = None,
    device: str | torch.device | None = None,
) -> WindowDetector:
    """Load WindowNet (default: the committed `ogul_hloc/weights/windownet.pt`), cached.

    ``flip_scales``: scales at which the mirrored image is also run and the outputs averaged
    (None: the checkpoint's setting, chosen on the validation split). ``device``: where it
    runs (None: CUDA when available).
    """
    p = Path(path) if path is not None else WEIGHTS_PATH
    flips = None if flip_scales is None else tuple(float(f) for f in flip_scales)
    det = _load_cached(str(p.resolve()), base_size, flips, str(resolve_device(device)))
    logger.debug("window detector %s, threshold %.3f", p, det.score_threshold)
    return det


DETECTORS = {"windownet": load_window_detector, "mser": MserDetector}


def get_detector(name: str, **kwargs) -> WindowDetector | MserDetector:
    """Detector by registry name: 'windownet' (learned) or 'mser' (learning-free)."""
    if name not in DETECTORS:
        raise KeyError(f"unknown detector {name!r}; available: {sorted(DETECTORS)}")
    return DETECTORS[name](**kwargs)
