"""Object-store stage: detect windows, derive perspective boxes, describe them, write objects.h5.

Mirrors hloc's ``extract_features``: a dict of presets ``confs`` and
``main(conf, image_dir, export_dir=None, image_list=None, objects_path=None, overwrite=False)``.
Per image: detect at the configured scales (O boxes), estimate vanishing points, adjust the boxes
to them (OA), detect on each rectified facade plane and map the boxes back (R), optionally adjust
those again (RA); fuse the selected sources with a quad-IoU NMS, describe the quads (GeM over a
dense map) and write one HDF5 group per image atomically (``io.StoreWriter``).
"""

from __future__ import annotations

import argparse
import copy
import functools
import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from . import logger, parallel
from .config import presets
from .detection.descriptors import DenseBackbone, backbone_class, describe_boxes, get_backbone
from .detection.detector import detect, get_detector
from .detection.external import read_detections
from .geometry.boxes import align_boxes
from .geometry.planes import rectify_planes
from .geometry.quads import boxes_to_quads, quad_areas, quad_iou, quads_to_boxes
from .geometry.scene import analyze_image
from .utils import io
from .utils.classes import WINDOW, class_index
from .utils.io import list_images
from .utils.weights import add_weights_option

if TYPE_CHECKING:
    from .geometry.types import SceneGeometry

# one box source: quads (M,4,2), scores (M,), source ids (M,), box VPs (M,2), planes (M,),
# classes (M,) (indices into utils.classes.BOX_CLASSES)
_Part = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
# detector conf keys that are options of detection.detector.detect
_DETECT_OPTIONS = ("score_threshold", "nms_iou")

# sources: which derivations to fuse (O, OA, R, RA); fusion_iou: quad-IoU NMS threshold;
# rectified_scales: detector scales on the rectified planes (None: the detector's scales).
_GEOMETRY = {
    "sources": ["OA", "RA"],
    "fusion_iou": 0.5,
    "max_boxes": 500,
    "min_area": 16.0,
    "rectified_scales": None,
}

# presets: the objects of the one preset table (ogul_hloc/presets/objects.yaml)
confs: dict[str, dict[str, Any]] = presets("objects")

_DESCRIPTOR_DEFAULTS = {"backbone": "raw", "weights": None, "pooling": "gem", "p": 3.0, "grid": 16}


# --------------------------------------------------------------------------------------------
# Fusion
# --------------------------------------------------------------------------------------------


def fuse_boxes(
    quads: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float = 0.5,
    max_boxes: int | None = None,
    priority: np.ndarray | None = None,
) -> np.ndarray:
    """Greedy quad-IoU NMS by score (ties: lower priority value first); kept indices."""
    m = len(quads)
    if m == 0:
        return np.zeros(0, np.int64)
    pr = np.zeros(m) if priority is None else np.asarray(priority, np.float64)
    order = np.lexsort((pr, -np.asarray(scores, np.float64)))
    iou = quad_iou(quads[order], quads[order])
    suppressed = np.zeros(m, bool)
    keep = []
    for r in range(m):
        if suppressed[r]:
            continue
        keep.append(r)
        suppressed |= iou[r] > iou_threshold
        if max_boxes is not None and len(keep) >= max_boxes:
            break
    return order[np.array(keep, np.int64)]


# --------------------------------------------------------------------------------------------
# Per-image processing
# --------------------------------------------------------------------------------------------


def _backbone(desc_conf: Mapping[str, Any], device: str | None) -> DenseBackbone:
    """The (cached) dense backbone of a descriptor conf (defaults merged)."""
    d = desc_conf
    kwargs = {k: d[k] for k in ("resize_max", "model_name", "n_bins", "sigmas") if k in d}
    if d["backbone"] != "aliked":
        kwargs.pop("model_name", None)
    if d["backbone"] != "raw":
        kwargs.pop("n_bins", None)
        kwargs.pop("sigmas", None)
        kwargs["device"] = device
    return get_backbone(d["backbone"], d.get("weights"), **kwargs)


def resolve_weights(conf: dict | None, weights_dir: str | Path | None) -> dict | None:
    """Point the box descriptors' weights into weights_dir, as their backbone says."""
    if conf is not None and weights_dir:
        desc = conf.get("descriptor", {})
        backbone = {**_DESCRIPTOR_DEFAULTS, **desc}["backbone"]
        backbone_class(backbone).resolve_weights(desc, weights_dir)
    return conf


def with_detector_weights(conf: Mapping[str, Any], path: str | Path) -> dict:
    """An objects conf whose WindowNet loads ``path`` instead of the shipped weights, written
    to its own store (output tagged with the file's stem and a hash of its bytes)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--detector-weights {path}: no such file")
    objects = copy.deepcopy(dict(conf))
    if objects["detector"].get("name", "windownet") != "windownet":
        return objects
    objects["detector"].setdefault("options", {})["path"] = str(path.resolve())
    digest = hashlib.sha1(path.read_bytes()).hexdigest()[:8]
    objects["output"] = f"{objects['output']}-{path.stem}-{digest}"
    return objects


def check_weights(conf: Mapping[str, Any]) -> None:
    """Fail now (one-line user error) when the box descriptors' weights are missing or offline.

    The backbone is cached, so the stage that follows loads it no second time.
    """
    _backbone({**_DESCRIPTOR_DEFAULTS, **conf.get("descriptor", {})}, conf.get("device"))


class ObjectPipeline:
    """Detector + geometry + descriptor for one conf; ``process(image)`` → store datasets.

    The conf's ``device`` (None: CUDA when available) places WindowNet and the ALIKED / D2-Net
    backbones; it is not part of the store's fingerprint.
    """

    def __init__(self, conf: Mapping[str, Any], need_detector: bool = True):
        self.conf = copy.deepcopy(dict(conf))
        self.device = self.conf.get("device")
        self.det_conf = dict(self.conf.get("detector", {}))
        self.geo_conf = {**_GEOMETRY, **self.conf.get("geometry", {})}
        self.desc_conf = {**_DESCRIPTOR_DEFAULTS, **self.conf.get("descriptor", {})}
        bad = set(self.geo_conf["sources"]) - set(io.BOX_SOURCES)
        if bad:
            raise ValueError(
                f"Unknown box sources {sorted(bad)}; expected a subset of {list(io.BOX_SOURCES)}"
            )
        self.detector = None
        if need_detector:
            options = dict(self.det_conf.get("options", {}))
            name = self.det_conf.get("name", "windownet")
            if name == "windownet":
                options.setdefault("device", self.device)
            self.detector = get_detector(name, **options)
        self.class_lut = _class_lut(self.detector)
        self.backbone = self._make_backbone()

    def _make_backbone(self) -> DenseBackbone:
        return _backbone(self.desc_conf, self.device)

    @property
    def descriptor_dim(self) -> int:
        """Dimension D of the box descriptors."""
        return int(self.backbone.dim)

    def attrs(self) -> dict[str, str]:
        """Group attrs: detector, geometry and descriptor settings as JSON strings."""
        return {
            "detector": io.json_attr({**self.det_conf, **self._detector_settings()}),
            "geometry": io.json_attr(self.geo_conf),
            "descriptor": io.json_attr({**self.desc_conf, **self.backbone.settings()}),
        }

    def _detector_settings(self) -> dict[str, Any]:
        """The loaded detector's effective settings (operating threshold, mirrored scales)."""
        keys = ("score_threshold", "base_size", "flip_scales")
        return {k: getattr(self.detector, k) for k in keys if hasattr(self.detector, k)}

    def _detect(
        self, image: np.ndarray, scales: Sequence[float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detector boxes (M,4), scores (M,) and classes (M,) at the conf's scales (or the
        given ones)."""
        kwargs = {k: v for k, v in self.det_conf.items() if k in _DETECT_OPTIONS}
        if scales is None:
            scales = self.det_conf.get("scales", (1.0, 2.0))
        out = detect(image, self.detector, scales=tuple(scales), return_classes=True, **kwargs)
        boxes = np.asarray(out[0], np.float32).reshape(-1, 4)
        scores = np.asarray(out[1], np.float32).reshape(-1)
        head = np.asarray(out[2], np.int64).reshape(-1) if len(out) > 2 else np.zeros(len(boxes))
        return boxes, scores, self.class_lut[head.astype(np.int64)]

    def process(
        self,
        image: np.ndarray,
        boxes: np.ndarray | None = None,
        scores: np.ndarray | None = None,
        name: str = "",
        classes: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """All store datasets of one RGB image (given boxes replace the detector's O boxes;
        their ``classes`` None: windows)."""
        if boxes is None:
            boxes, scores, classes = self._detect(image)
        boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
        scores = (
            np.ones(len(boxes), np.float32) if scores is None else np.asarray(scores, np.float32)
        )
        classes = (
            np.full(len(boxes), WINDOW, np.int8)
            if classes is None
            else np.asarray(classes, np.int8).reshape(-1)
        )
        geom, vps, vp_kinds = self._geometry(image, name)
        sources = list(self.geo_conf["sources"])
        parts = self._source_o(boxes, scores, classes, sources) + self._source_oa(
            boxes, scores, classes, geom, sources
        )
        if ("R" in sources or "RA" in sources) and geom is not None and self.detector is not None:
            parts += self._sources_r(image, geom, name, sources)
        out = self._fuse_and_describe(image, parts)
        out["vps"], out["vp_kinds"] = vps, vp_kinds
        return out

    @staticmethod
    def _geometry(image: np.ndarray, name: str) -> tuple[Any, np.ndarray, np.ndarray]:
        """Scene geometry, VPs and VP kinds; (None, no VPs) when it fails on this image."""
        try:
            geom = analyze_image(image)
            return (geom, *geometry_vps(geom))
        except Exception as e:  # degenerate geometry must not lose the boxes
            logger.warning(
                "Geometry failed on image %s (%s); keeping axis-aligned boxes only", name, e
            )
            return None, np.zeros((0, 3)), np.zeros(0, np.int8)

    @staticmethod
    def _source_o(
        boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, sources: list[str]
    ) -> list[_Part]:
        """O: the detector's axis-aligned boxes."""
        if "O" not in sources or len(boxes) == 0:
            return []
        none = -np.ones((len(boxes), 2), np.int16)
        src = np.full(len(boxes), 0, np.uint8)
        plane = -np.ones(len(boxes), np.int16)
        return [(boxes_to_quads(boxes), scores, src, none, plane, classes)]

    def _source_oa(
        self,
        boxes: np.ndarray,
        scores: np.ndarray,
        classes: np.ndarray,
        geom: Any,
        sources: list[str],
    ) -> list[_Part]:
        """OA: the detector's boxes adjusted to the vanishing points.

        Boxes that could not be adjusted stay axis-aligned (source O) unless O is also kept.
        """
        if "OA" not in sources:
            return []
        q, v, ok = self._align(boxes, geom)
        src = np.where(ok, 1, 0).astype(np.uint8)
        keep = ok | ("O" not in sources)
        return _nonempty([(q[keep], scores[keep], src[keep], v[keep], v[keep, 1], classes[keep])])

    def _sources_r(
        self, image: np.ndarray, geom: Any, name: str, sources: list[str]
    ) -> list[_Part]:
        """R: boxes detected on the rectified planes, mapped back; RA: those adjusted again.

        RA boxes that could not be adjusted stay R unless R is also kept.
        """
        rq, rs, rv, rc = self._rectified(image, geom, name)
        parts: list[_Part] = []
        if "R" in sources:
            parts.append((rq, rs, np.full(len(rq), 2, np.uint8), rv, rv[:, 1], rc))
        if "RA" in sources and len(rq):
            q, v, ok = self._align(quads_to_boxes(rq).astype(np.float32), geom)
            q = np.where(ok[:, None, None], q, rq)
            v = np.where(ok[:, None], v, rv)
            src = np.where(ok, 3, 2).astype(np.uint8)
            keep = ok | ("R" not in sources)
            parts.append((q[keep], rs[keep], src[keep], v[keep], v[keep, 1], rc[keep]))
        return _nonempty(parts)

    def _fuse_and_describe(self, image: np.ndarray, parts: list[_Part]) -> dict[str, np.ndarray]:
        """Drop invalid or out-of-image quads, fuse the sources by quad-IoU NMS, describe."""
        d = self.backbone.dim
        if not parts:
            return io.empty_objects(d)
        quads = np.concatenate([p[0] for p in parts]).astype(np.float32)
        sc = np.concatenate([p[1] for p in parts]).astype(np.float32)
        src = np.concatenate([p[2] for p in parts]).astype(np.uint8)
        bvps = np.concatenate([p[3] for p in parts]).astype(np.int16)
        plane = np.concatenate([p[4] for p in parts]).astype(np.int16)
        cls = np.concatenate([p[5] for p in parts]).astype(np.int8)
        h, w = image.shape[:2]
        valid = np.isfinite(quads).all((1, 2)) & (quad_areas(quads) >= self.geo_conf["min_area"])
        # Drop quads entirely outside the image (e.g. a rectification artefact).
        cx, cy = quads[..., 0].mean(1), quads[..., 1].mean(1)
        valid &= (cx > -0.5) & (cx < w - 0.5) & (cy > -0.5) & (cy < h - 0.5)
        # On equal scores prefer VP-adjusted boxes, then rectified ones: OA, RA, R, O.
        pref = np.array([3, 0, 2, 1])[src[valid]]
        keep = np.nonzero(valid)[0][
            fuse_boxes(
                quads[valid],
                sc[valid],
                self.geo_conf["fusion_iou"],
                self.geo_conf["max_boxes"],
                pref,
            )
        ]
        if len(keep) == 0:
            return io.empty_objects(d)
        quads = quads[keep]
        desc = describe_boxes(
            image,
            quads,
            self.backbone,
            pooling=self.desc_conf["pooling"],
            p=float(self.desc_conf.get("p", 3.0)),
            grid=int(self.desc_conf.get("grid", 16)),
        )
        return {
            "boxes": quads,
            "box_scores": sc[keep],
            "box_source": src[keep],
            "box_descriptors": desc,
            "box_vps": bvps[keep],
            "box_plane": plane[keep],
            "box_class": cls[keep],
        }

    @staticmethod
    def _align(
        boxes: np.ndarray, geom: SceneGeometry | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """VP-adjusted quads, their [vertical, horizontal] VP ids and an ok mask (else as-is)."""
        q0 = boxes_to_quads(boxes)
        if geom is None or len(boxes) == 0:
            return q0, -np.ones((len(boxes), 2), np.int16), np.zeros(len(boxes), bool)
        q, v, ok = align_boxes(boxes, geom)
        q = np.asarray(q, np.float32).reshape(-1, 4, 2)
        v = np.asarray(v).reshape(-1, 2).astype(np.int16)
        ok = np.asarray(ok, bool).reshape(-1) & np.isfinite(q).all((1, 2))
        q = np.where(ok[:, None, None], q, q0)
        v = np.where(ok[:, None], v, -1).astype(np.int16)
        return q, v, ok

    def _rectified(
        self, image: np.ndarray, geom: SceneGeometry, name: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Quads, scores, plane VP ids and classes of the boxes detected on each rectified
        plane."""
        try:
            planes = rectify_planes(image, geom)
        except Exception as e:
            logger.warning("Rectification failed on image %s (%s); no R boxes", name, e)
            planes = []
        qs, ss, vs, cs = [], [], [], []
        for plane in planes:
            b, s, c = self._detect(
                np.ascontiguousarray(plane.image), self.geo_conf["rectified_scales"]
            )
            if len(b) == 0:
                continue
            q = np.asarray(plane.boxes_to_original(b), np.float32).reshape(-1, 4, 2)
            pv = np.asarray(plane.vp_ids).reshape(-1)
            pv = np.resize(pv, 2) if pv.size else np.array([-1, -1])
            keep = np.isfinite(q).all((1, 2))
            # the plane's own columns (a plane may be several runs of columns), else its span
            cols = plane.column_mask if plane.column_mask is not None else plane.columns
            keep &= _in_plane_columns(q, cols, image.shape[1])
            qs.append(q[keep])
            ss.append(s[keep])
            cs.append(c[keep])
            vs.append(np.broadcast_to(pv.astype(np.int16), (int(keep.sum()), 2)))
        if not qs:
            return (
                np.zeros((0, 4, 2), np.float32),
                np.zeros(0, np.float32),
                np.zeros((0, 2), np.int16),
                np.zeros(0, np.int8),
            )
        vs_all = np.concatenate(vs).astype(np.int16)
        return np.concatenate(qs), np.concatenate(ss), vs_all, np.concatenate(cs)


def _class_lut(detector: Any) -> np.ndarray:
    """BOX_CLASSES index of each of a detector's classes (``classes`` names; none: windows)."""
    names = getattr(detector, "classes", None) or ("window",)
    try:
        return np.array([class_index(str(n)) for n in names], np.int8)
    except ValueError as e:
        raise ValueError(f"detector {getattr(detector, 'name', detector)!r}: {e}") from None


def _nonempty(parts: list[_Part]) -> list[_Part]:
    """The parts that hold at least one box."""
    return [p for p in parts if len(p[0])]


def geometry_vps(geom: Any) -> tuple[np.ndarray, np.ndarray]:
    """(K,3) float64 VPs and (K,) int8 kinds of a SceneGeometry (``.vps`` object or array)."""
    v = geom.vps
    if hasattr(v, "vps"):
        vps, kinds = v.vps, v.kinds
    else:
        vps, kinds = v, geom.kinds
    vps = np.asarray(vps, np.float64).reshape(-1, 3)
    return vps, np.asarray(kinds).reshape(-1).astype(np.int8)


def _in_plane_columns(quads: np.ndarray, columns: Any, width: int) -> np.ndarray:
    """Whether each quad's centre lies in a plane's columns (bool mask (W,), or (x0, x1))."""
    cx = quads[..., 0].mean(1)
    cols = np.asarray(columns)
    if cols.dtype == bool and cols.ndim == 1 and len(cols) == width:
        idx = np.clip(np.round(cx).astype(int), 0, width - 1)
        return cols[idx]
    if cols.size == 2:
        return (cx >= cols.min() - 0.5) & (cx <= cols.max() + 0.5)
    return np.ones(len(quads), bool)


# --------------------------------------------------------------------------------------------
# Stage entry point
# --------------------------------------------------------------------------------------------


# recorded, not compared on resume: where the descriptor's weights lie (one file per model
# name; a relative and an absolute path to it are one store)
OBJECTS_FINGERPRINT_IGNORED = ("conf.descriptor.weights",)


def objects_fingerprint(pipeline: ObjectPipeline) -> dict:
    """What an objects store's items depend on: detector, geometry and descriptor settings."""
    return {"conf": {k: json.loads(v) for k, v in pipeline.attrs().items()}}


def run_pipeline(
    pipeline: ObjectPipeline,
    image_dir: Path,
    names: list[str],
    objects_path: Path,
    overwrite: bool = False,
    detections: Mapping[str, tuple[np.ndarray, ...]] | None = None,
    opts: parallel.RayOptions | None = None,
    worker_conf: Mapping[str, Any] | None = None,
) -> Path:
    """Process and store the named images, skipping those already in the store (resumable).

    Resuming a store written with other settings is refused (``overwrite``: the whole
    store); unreadable images are skipped and named in an error at the end. ``opts``: run on
    Ray workers (detector path only; they build their pipelines from ``worker_conf``, default
    ``pipeline.conf``), this process writing the store.
    """
    attrs = pipeline.attrs()
    bad: list[str] = []
    fp = objects_fingerprint(pipeline)
    with io.StoreWriter(
        objects_path, "objects", fp, overwrite, ignore=OBJECTS_FINGERPRINT_IGNORED
    ) as w:
        done = w.done()
        todo = [n for n in names if n not in done]
        if len(todo) < len(names):
            logger.info("Skipping %d images already in %s", len(names) - len(todo), objects_path)
        serial = todo
        if opts is not None and detections is None and todo:
            wconf = pipeline.conf if worker_conf is None else worker_conf
            bad, serial = _detect_parallel(wconf, attrs, image_dir, todo, w, opts), []
        for name in tqdm(serial, desc="objects", disable=len(serial) < 2):
            try:
                image = io.read_image(image_dir / name)
            except io.InputError as e:
                logger.error("%s", e)
                bad.append(f"{name} ({e})")
                continue
            boxes = scores = classes = None
            if detections is not None:
                det = detections.get(name, (np.zeros((0, 4), np.float32), np.zeros(0)))
                boxes, scores = det[0], det[1]
                classes = det[2] if len(det) > 2 else None
            extra = {} if classes is None else {"classes": classes}
            out = pipeline.process(image, boxes, scores, name=name, **extra)
            w.write(*_objects_item(name, out, attrs))
        total = len(w.done())
    if bad:
        raise io.InputError(
            f"{len(bad)} of {len(todo)} images could not be read and have no objects in "
            f"{objects_path}: {'; '.join(bad[:5])}" + (" ..." if len(bad) > 5 else "")
        )
    logger.info("Object store: %d images in %s", total, objects_path)
    return objects_path


def _objects_item(name: str, out: dict, attrs: dict) -> tuple[str, dict, dict]:
    """The store item (name, datasets, attrs) of one image's ``ObjectPipeline.process`` output."""
    data, clean = io.objects_item(
        name,
        out["boxes"],
        out["box_scores"],
        out["box_source"],
        out["box_descriptors"],
        out["vps"],
        out["vp_kinds"],
        out["box_vps"],
        out["box_plane"],
        attrs,
        box_class=out.get("box_class"),
    )
    return name, data, clean


# images per Ray task (each takes about a second)
DEFAULT_CHUNK_IMAGES = 1


class DetectWorker:
    """A Ray worker's payload: the object pipeline (detector, geometry, box descriptors),
    built once on ``device`` (unless the conf names one); image names → store items."""

    def __init__(self, conf: dict, attrs: dict, image_dir: Path, device: str):
        conf = copy.deepcopy(conf)
        if conf.get("device") is None:
            conf["device"] = device
        self.pipeline = ObjectPipeline(conf)
        self.attrs, self.image_dir = attrs, image_dir

    def __call__(self, names: list[str]) -> dict:
        """{"items": [(name, datasets, attrs)], "bad": ["name (error)"]}."""
        items, bad = [], []
        for name in names:
            try:
                image = io.read_image(self.image_dir / name)
            except io.InputError as e:
                bad.append(f"{name} ({e})")
                continue
            items.append(_objects_item(name, self.pipeline.process(image, name=name), self.attrs))
        return {"items": items, "bad": bad}


def _detect_parallel(
    conf: Mapping[str, Any],
    attrs: dict[str, str],
    image_dir: Path,
    todo: list[str],
    writer: io.StoreWriter,
    opts: parallel.RayOptions,
) -> list[str]:
    """Detect on Ray workers; this process writes each chunk's items. The unreadable images."""
    factory = functools.partial(DetectWorker, conf, attrs, image_dir)
    return parallel.run_image_chunks(factory, todo, opts, writer, DEFAULT_CHUNK_IMAGES, "objects")


def main(
    conf: Mapping[str, Any],
    image_dir: str | Path,
    export_dir: str | Path | None = None,
    image_list: str | Path | Iterable[str] | None = None,
    objects_path: str | Path | None = None,
    overwrite: bool = False,
    workers: int = 0,
    ray_address: str | None = None,
    ray: dict | None = None,
) -> Path:
    """Run the object-store stage on a folder of images; returns the path of objects.h5.

    ``workers`` N >= 1 runs it on N Ray actors (``ray_address``, ``ray``: see
    ``match_features.main``); this process writes the store.
    """
    opts = parallel.ray_options(workers, ray_address, ray)
    image_dir = Path(image_dir)
    if objects_path is None:
        if export_dir is None:
            raise ValueError("Give export_dir or objects_path")
        objects_path = Path(export_dir) / (conf.get("output", "objects") + ".h5")
    objects_path = Path(objects_path)
    io.check_output_path(objects_path, {"images": image_dir})
    names = list_images(image_dir, image_list)
    logger.info(
        "Detecting objects in %d images with conf:\n%s", len(names), json.dumps(conf, default=str)
    )
    # the driver of a Ray run needs the pipeline for its settings only: it stays on the CPU
    pipeline = ObjectPipeline(conf if opts is None else {**conf, "device": "cpu"})
    return run_pipeline(
        pipeline, image_dir, names, objects_path, overwrite=overwrite, opts=opts, worker_conf=conf
    )


def import_detections(
    detections_path: str | Path,
    image_dir: str | Path,
    objects_path: str | Path,
    conf: Mapping[str, Any] | None = None,
    fmt: str = "auto",
    overwrite: bool = False,
) -> Path:
    """Adjust, describe and store external detections; unknown image names raise an error.

    The boxes go through the same perspective adjustment (source OA) and box descriptors as
    detector output; the rectified-image sources R/RA need a detector and are skipped.
    """
    image_dir = Path(image_dir)
    conf = dict(conf if conf is not None else confs["windownet-aliked"])
    names_on_disk = list_images(image_dir) if image_dir.is_dir() else []
    dets = _finite_detections(read_detections(detections_path, fmt, names_on_disk))
    on_disk = set(names_on_disk)
    unknown = sorted(n for n in dets if n not in on_disk and not (image_dir / n).is_file())
    if unknown:
        raise ValueError(
            f"{len(unknown)} image names in {detections_path} are not images under {image_dir}: "
            f"{unknown[:10]}" + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else "")
        )
    geo = dict(conf.get("geometry", {}))
    sources = [s for s in geo.get("sources", ["OA"]) if s in ("O", "OA")]
    if len(sources) < len(geo.get("sources", [])):
        logger.info("External detections: rectified-image sources (R, RA) need a detector; skipped")
    geo["sources"] = sources or ["OA"]
    conf["geometry"] = geo
    conf["detector"] = {"name": "external", "path": str(detections_path), "format": fmt}
    pipeline = ObjectPipeline(conf, need_detector=False)
    n_boxes = sum(len(d[0]) for d in dets.values())
    logger.info("Importing %d boxes on %d images from %s", n_boxes, len(dets), detections_path)
    return run_pipeline(
        pipeline, image_dir, sorted(dets), Path(objects_path), overwrite, detections=dets
    )


def _finite_detections(dets: dict) -> dict:
    """The detections without boxes or scores holding NaN/Inf (dropped, with a count)."""
    out, dropped = {}, 0
    for name, det in dets.items():
        boxes = np.asarray(det[0], np.float32).reshape(-1, 4)
        scores = np.asarray(det[1], np.float32).reshape(-1)
        classes = np.asarray(det[2] if len(det) > 2 else np.zeros(len(boxes)), np.int64)
        ok = np.isfinite(boxes).all(1) & np.isfinite(scores)
        dropped += int((~ok).sum())
        out[name] = (boxes[ok], scores[ok], classes.reshape(-1)[ok])
    if dropped:
        logger.warning(
            "External detections: dropped %d boxes with NaN/Inf coordinates or scores", dropped
        )
    return out


def cli(argv: list[str] | None = None) -> Path:
    """ogul detect --images DIR --out OBJECTS.h5 [--conf NAME] [--weights-dir DIR]."""
    parser = argparse.ArgumentParser(prog="ogul detect", description=__doc__.splitlines()[0])
    parser.add_argument("--images", "--image_dir", dest="image_dir", type=Path, required=True)
    parser.add_argument("--out", "--objects_path", dest="objects_path", type=Path)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--image-list", "--image_list", dest="image_list", type=Path)
    parser.add_argument("--conf", default="windownet-aliked", choices=list(confs))
    add_weights_option(parser, "folder holding aliked/ (or the box-descriptor weights file)")
    parser.add_argument(
        "--detections",
        type=Path,
        default=None,
        help="import external detections (COCO JSON or text) instead of detecting",
    )
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: cuda if any)")
    parallel.add_cli_options(parser)
    args = parser.parse_args(argv)
    conf = copy.deepcopy(confs[args.conf])
    if args.weights_dir is not None:
        conf["descriptor"]["weights"] = str(args.weights_dir)
    if args.device is not None:
        conf["device"] = args.device
    if args.objects_path is None and args.export_dir is None:
        parser.error("give --out OBJECTS.h5 (or --export_dir)")
    if args.detections is not None:
        return import_detections(
            args.detections, args.image_dir, args.objects_path, conf, overwrite=args.overwrite
        )
    return main(
        conf,
        args.image_dir,
        args.export_dir,
        args.image_list,
        args.objects_path,
        args.overwrite,
        **parallel.cli_kwargs(args),
    )


if __name__ == "__main__":
    cli()
