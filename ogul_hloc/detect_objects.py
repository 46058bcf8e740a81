"""Object-store stage: detect windows, derive perspective boxes, describe them, write objects.h5.

Mirrors hloc's ``extract_features``: a dict of presets ``confs`` and
``main(conf, image_dir, export_dir=None, image_list=None, objects_path=None, overwrite=False)``.
Per image: detect at the configured scales (O boxes), estimate vanishing points, adjust the boxes
to them (OA), detect on each rectified facade plane and map the boxes back (R), optionally adjust
those again (RA); fuse the selected sources with a quad-IoU NMS, describe the quads (GeM over a
dense map) and write one HDF5 group per image atomically (``io.write_group``).
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from . import logger
from .detection.descriptors import DenseBackbone, describe_boxes, get_backbone, quad_areas
from .geometry.quads import quad_iou
from .utils import io
from .utils.io import list_images

SOURCE_NAMES = {v: k for k, v in io.BOX_SOURCES.items()}
SOURCE_COLOURS = {"O": "tab:blue", "OA": "tab:green", "R": "tab:orange", "RA": "tab:red"}

# sources: which derivations to fuse (O, OA, R, RA); fusion_iou: quad-IoU NMS threshold;
# rectified_scales: detector scales on the rectified planes (None: the detector's scales).
_GEOMETRY = {
    "sources": ["OA", "RA"],
    "fusion_iou": 0.5,
    "max_boxes": 500,
    "min_area": 16.0,
    "rectified_scales": None,
}

confs: dict[str, dict[str, Any]] = {
    # Default: learned detector, both derivations adjusted to the VPs ((O + R)·A, table 2), ALIKED
    # dense map + GeM (table 4's "D2-Net + GeM" role, with weights that are available here).
    "windownet-aliked": {
        "output": "objects-windownet-aliked",
        "detector": {"name": "windownet", "scales": [1.0, 2.0]},
        "geometry": dict(_GEOMETRY),
        "descriptor": {
            "backbone": "aliked",
            # None: $OGUL_ALIKED_WEIGHTS or ../shared/weights/aliked/aliked-n16.pth
            "weights": None,
            "model_name": "aliked-n16",
            "pooling": "gem",
            "p": 3.0,
            "grid": 16,
            "resize_max": 512,
        },
    },
    "windownet-raw": {
        "output": "objects-windownet-raw",
        "detector": {"name": "windownet", "scales": [1.0, 2.0]},
        "geometry": dict(_GEOMETRY),
        "descriptor": {
            "backbone": "raw",
            "pooling": "gem",
            "p": 3.0,
            "grid": 16,
            "resize_max": 640,
        },
    },
    "windownet-d2net": {
        "output": "objects-windownet-d2net",
        "detector": {"name": "windownet", "scales": [1.0, 2.0]},
        "geometry": dict(_GEOMETRY),
        "descriptor": {
            "backbone": "d2net",
            # None: $OGUL_D2NET_WEIGHTS or ogul_hloc/weights/d2_tf.pth (user-supplied)
            "weights": None,
            "pooling": "gem",
            "p": 3.0,
            "grid": 16,
            "resize_max": 640,
        },
    },
    "windownet-aliked-avg": {
        "output": "objects-windownet-aliked-avg",
        "detector": {"name": "windownet", "scales": [1.0, 2.0]},
        "geometry": dict(_GEOMETRY),
        "descriptor": {
            "backbone": "aliked",
            "weights": None,
            "model_name": "aliked-n16",
            "pooling": "avg",
            "grid": 16,
            "resize_max": 512,
        },
    },
    "mser-raw": {
        "output": "objects-mser-raw",
        "detector": {"name": "mser", "scales": [1.0, 2.0]},
        "geometry": dict(_GEOMETRY),
        "descriptor": {
            "backbone": "raw",
            "pooling": "gem",
            "p": 3.0,
            "grid": 16,
            "resize_max": 640,
        },
    },
}

_DESCRIPTOR_DEFAULTS = {"backbone": "raw", "weights": None, "pooling": "gem", "p": 3.0, "grid": 16}


# --------------------------------------------------------------------------------------------
# Store writing
# --------------------------------------------------------------------------------------------


def _json_attr(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def write_objects(
    path: str | Path,
    name: str,
    quads: np.ndarray,
    scores: np.ndarray,
    sources: np.ndarray,
    descriptors: np.ndarray,
    vps: np.ndarray | None = None,
    vp_kinds: np.ndarray | None = None,
    box_vps: np.ndarray | None = None,
    box_plane: np.ndarray | None = None,
    attrs: Mapping[str, Any] | None = None,
    overwrite: bool = True,
) -> None:
    """Validate, cast to the DESIGN.md dtypes and write one image's objects atomically."""
    quads = np.asarray(quads, np.float32).reshape(-1, 4, 2)
    m = len(quads)
    scores = np.asarray(scores, np.float32).reshape(-1)
    sources = np.asarray(sources).reshape(-1)
    if sources.dtype.kind in "US":
        sources = np.array([io.BOX_SOURCES[str(s)] for s in sources], np.uint8)
    sources = sources.astype(np.uint8)
    descriptors = np.asarray(descriptors, np.float32)
    if descriptors.ndim != 2:
        descriptors = (
            descriptors.reshape(-1, m) if descriptors.size else np.zeros((0, m), np.float32)
        )
    vps = np.zeros((0, 3)) if vps is None else np.asarray(vps, np.float64).reshape(-1, 3)
    vp_kinds = np.zeros(len(vps), np.int8) if vp_kinds is None else np.asarray(vp_kinds)
    box_vps = -np.ones((m, 2)) if box_vps is None else np.asarray(box_vps).reshape(-1, 2)
    box_plane = -np.ones(m) if box_plane is None else np.asarray(box_plane).reshape(-1)
    for key, arr in (
        ("box_scores", scores),
        ("box_source", sources),
        ("box_vps", box_vps),
        ("box_plane", box_plane),
    ):
        if len(arr) != m:
            raise ValueError(f"Objects of '{name}': {m} boxes but {key} has {len(arr)} entries")
    if descriptors.shape[1] != m:
        raise ValueError(
            f"Objects of '{name}': {m} boxes but descriptors have shape "
            f"{descriptors.shape} (want D×M)"
        )
    if len(vp_kinds) != len(vps):
        raise ValueError(f"Objects of '{name}': {len(vps)} VPs but {len(vp_kinds)} VP kinds")
    if m and (sources > 3).any():
        raise ValueError(f"Objects of '{name}': box_source must be in 0..3 (O, OA, R, RA)")
    data = {
        "boxes": quads,
        "box_scores": scores,
        "box_source": sources,
        "box_descriptors": descriptors,
        "vps": vps,
        "vp_kinds": vp_kinds.astype(np.int8),
        "box_vps": box_vps.astype(np.int16),
        "box_plane": box_plane.astype(np.int16),
    }
    clean = {
        k: (v if isinstance(v, (str, int, float)) else _json_attr(v))
        for k, v in (attrs or {}).items()
    }
    io.write_group(path, name, data, clean, overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# Quad IoU + fusion
# --------------------------------------------------------------------------------------------


def quad_iou_matrix(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """(Ma, Mb) IoU of convex quads (ogul_hloc.geometry.quads.quad_iou, NaN -> 0)."""
    qa = np.asarray(qa, np.float64).reshape(-1, 4, 2)
    qb = np.asarray(qb, np.float64).reshape(-1, 4, 2)
    if len(qa) == 0 or len(qb) == 0:
        return np.zeros((len(qa), len(qb)))
    return np.nan_to_num(np.asarray(quad_iou(qa, qb), np.float64))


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
    iou = quad_iou_matrix(quads[order], quads[order])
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


def boxes_to_quads(boxes: np.ndarray) -> np.ndarray:
    """Axis-aligned x0,y0,x1,y1 (M,4) → quads (M,4,2) TL, TR, BR, BL."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    x0, y0, x1, y1 = b.T
    return np.stack(
        [
            np.stack([x0, y0], -1),
            np.stack([x1, y0], -1),
            np.stack([x1, y1], -1),
            np.stack([x0, y1], -1),
        ],
        1,
    )


def quads_to_boxes(quads: np.ndarray) -> np.ndarray:
    """Bounding rectangles (M,4) x0,y0,x1,y1 of quads (M,4,2)."""
    q = np.asarray(quads, np.float32).reshape(-1, 4, 2)
    return np.concatenate([q.min(1), q.max(1)], -1)


_GEOMETRY_MODULES = {"analyze_image": "scene", "align_boxes": "boxes", "rectify_planes": "planes"}


def _geometry_fn(name: str):
    """A function of the geometry package (its __init__ or the submodule that defines it)."""
    import importlib

    pkg = importlib.import_module("ogul_hloc.geometry")
    fn = getattr(pkg, name, None)
    if fn is None:
        fn = getattr(importlib.import_module(f"ogul_hloc.geometry.{_GEOMETRY_MODULES[name]}"), name)
    return fn


def _call_with_supported(fn, *args, **kwargs):
    """Call fn with only the keyword arguments its signature accepts."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return fn(*args, **kwargs)
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return fn(*args, **kwargs)
    return fn(*args, **{k: v for k, v in kwargs.items() if k in params})


class ObjectPipeline:
    """Detector + geometry + descriptor for one conf; ``process(image)`` → store datasets."""

    def __init__(self, conf: Mapping[str, Any], need_detector: bool = True):
        self.conf = copy.deepcopy(dict(conf))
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
            from .detection.detector import get_detector

            options = dict(self.det_conf.get("options", {}))
            self.detector = get_detector(self.det_conf.get("name", "windownet"), **options)
        self.backbone = self._make_backbone()

    def _make_backbone(self) -> DenseBackbone:
        d = self.desc_conf
        kwargs = {k: d[k] for k in ("resize_max", "model_name", "n_bins", "sigmas") if k in d}
        if d["backbone"] != "aliked":
            kwargs.pop("model_name", None)
        if d["backbone"] != "raw":
            kwargs.pop("n_bins", None)
            kwargs.pop("sigmas", None)
        return get_backbone(d["backbone"], d.get("weights"), **kwargs)

    @property
    def descriptor_dim(self) -> int:
        """Dimension D of the box descriptors."""
        return int(self.backbone.dim)

    def attrs(self) -> dict[str, str]:
        """Group attrs: detector, geometry and descriptor settings as JSON strings."""
        return {
            "detector": _json_attr({**self.det_conf, **self._detector_settings()}),
            "geometry": _json_attr(self.geo_conf),
            "descriptor": _json_attr({**self.desc_conf, **self.backbone.settings()}),
        }

    def _detector_settings(self) -> dict[str, Any]:
        """The loaded detector's effective settings (operating threshold, mirrored scales)."""
        keys = ("score_threshold", "base_size", "flip_scales")
        return {k: getattr(self.detector, k) for k in keys if hasattr(self.detector, k)}

    def _detect(self, image: np.ndarray, scales=None) -> tuple[np.ndarray, np.ndarray]:
        from .detection.detector import detect

        kwargs = {k: v for k, v in self.det_conf.items() if k not in ("name", "scales", "options")}
        if scales is None:
            scales = self.det_conf.get("scales", (1.0, 2.0))
        scales = tuple(scales)
        boxes, scores = _call_with_supported(detect, image, self.detector, scales=scales, **kwargs)
        boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
        scores = np.asarray(scores, np.float32).reshape(-1)
        return boxes, scores

    def process(
        self,
        image: np.ndarray,
        boxes: np.ndarray | None = None,
        scores: np.ndarray | None = None,
        name: str = "",
    ) -> dict[str, np.ndarray]:
        """All store datasets of one RGB image (given boxes replace the detector's O boxes)."""
        analyze_image = _geometry_fn("analyze_image")
        sources = list(self.geo_conf["sources"])
        if boxes is None:
            boxes, scores = self._detect(image)
        boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
        scores = (
            np.ones(len(boxes), np.float32) if scores is None else np.asarray(scores, np.float32)
        )
        try:
            geom = analyze_image(image)
            vps, vp_kinds = geometry_vps(geom)
        except Exception as e:  # degenerate geometry must not lose the boxes
            logger.warning(
                "Geometry failed on image %s (%s); keeping axis-aligned boxes only", name, e
            )
            geom, vps, vp_kinds = None, np.zeros((0, 3)), np.zeros(0, np.int8)

        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

        def add(q, s, src, bvps, plane):
            if len(q):
                parts.append((q, s, src, bvps, plane))

        o_quads = boxes_to_quads(boxes)
        none_vps = -np.ones((len(boxes), 2), np.int16)
        if "O" in sources:
            add(
                o_quads,
                scores,
                np.full(len(boxes), 0, np.uint8),
                none_vps,
                -np.ones(len(boxes), np.int16),
            )
        if "OA" in sources:
            q, v, ok = self._align(boxes, geom)
            src = np.where(ok, 1, 0).astype(np.uint8)
            # Boxes that could not be adjusted stay axis-aligned (source O) unless O is also kept.
            keep = ok | ("O" not in sources)
            add(q[keep], scores[keep], src[keep], v[keep], v[keep, 1])
        if ("R" in sources or "RA" in sources) and geom is not None and self.detector is not None:
            rq, rs, rv = self._rectified(image, geom, name)
            if "R" in sources:
                add(rq, rs, np.full(len(rq), 2, np.uint8), rv, rv[:, 1])
            if "RA" in sources and len(rq):
                q, v, ok = self._align(quads_to_boxes(rq), geom)
                q = np.where(ok[:, None, None], q, rq)
                v = np.where(ok[:, None], v, rv)
                src = np.where(ok, 3, 2).astype(np.uint8)
                keep = ok | ("R" not in sources)
                add(q[keep], rs[keep], src[keep], v[keep], v[keep, 1])

        d = self.backbone.dim
        if not parts:
            out = io.empty_objects(d)
            out["vps"], out["vp_kinds"] = vps, vp_kinds
            return out
        quads = np.concatenate([p[0] for p in parts]).astype(np.float32)
        sc = np.concatenate([p[1] for p in parts]).astype(np.float32)
        src = np.concatenate([p[2] for p in parts]).astype(np.uint8)
        bvps = np.concatenate([p[3] for p in parts]).astype(np.int16)
        plane = np.concatenate([p[4] for p in parts]).astype(np.int16)
        h, w = image.shape[:2]
        valid = np.isfinite(quads).all((1, 2)) & (quad_areas(quads) >= self.geo_conf["min_area"])
        # Drop quads entirely outside the image (e.g. a rectification artefact).
        cx, cy = quads[..., 0].mean(1), quads[..., 1].mean(1)
        valid &= (cx > -0.5) & (cx < w - 0.5) & (cy > -0.5) & (cy < h - 0.5)
        quads, sc, src, bvps, plane = quads[valid], sc[valid], src[valid], bvps[valid], plane[valid]
        # On equal scores prefer VP-adjusted boxes, then rectified ones: OA, RA, R, O.
        pref = np.array([3, 0, 2, 1])[src]
        keep = fuse_boxes(
            quads, sc, self.geo_conf["fusion_iou"], self.geo_conf.get("max_boxes"), pref
        )
        quads, sc, src, bvps, plane = quads[keep], sc[keep], src[keep], bvps[keep], plane[keep]
        if len(quads) == 0:
            out = io.empty_objects(d)
            out["vps"], out["vp_kinds"] = vps, vp_kinds
            return out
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
            "box_scores": sc,
            "box_source": src,
            "box_descriptors": desc,
            "vps": vps,
            "vp_kinds": vp_kinds,
            "box_vps": bvps,
            "box_plane": plane,
        }

    @staticmethod
    def _align(boxes: np.ndarray, geom) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q0 = boxes_to_quads(boxes)
        if geom is None or len(boxes) == 0:
            return q0, -np.ones((len(boxes), 2), np.int16), np.zeros(len(boxes), bool)
        q, v, ok = _geometry_fn("align_boxes")(boxes, geom)
        q = np.asarray(q, np.float32).reshape(-1, 4, 2)
        v = np.asarray(v).reshape(-1, 2).astype(np.int16)
        ok = np.asarray(ok, bool).reshape(-1) & np.isfinite(q).all((1, 2))
        q = np.where(ok[:, None, None], q, q0)
        v = np.where(ok[:, None], v, -1).astype(np.int16)
        return q, v, ok

    def _rectified(self, image: np.ndarray, geom, name: str):
        try:
            planes = _geometry_fn("rectify_planes")(image, geom)
        except Exception as e:
            logger.warning("Rectification failed on image %s (%s); no R boxes", name, e)
            planes = []
        qs, ss, vs = [], [], []
        for plane in planes:
            b, s = self._detect(
                np.ascontiguousarray(plane.image), self.geo_conf["rectified_scales"]
            )
            if len(b) == 0:
                continue
            q = np.asarray(plane.boxes_to_original(b), np.float32).reshape(-1, 4, 2)
            pv = np.asarray(getattr(plane, "vp_ids", (-1, -1))).reshape(-1)
            pv = np.resize(pv, 2) if pv.size else np.array([-1, -1])
            keep = np.isfinite(q).all((1, 2))
            # the plane's own columns (a plane may be several runs of columns), else its span
            cols = getattr(plane, "column_mask", None)
            if cols is None:
                cols = getattr(plane, "columns", None)
            if cols is not None:
                keep &= _in_plane_columns(q, cols, image.shape[1])
            qs.append(q[keep])
            ss.append(s[keep])
            vs.append(np.broadcast_to(pv.astype(np.int16), (int(keep.sum()), 2)))
        if not qs:
            return (
                np.zeros((0, 4, 2), np.float32),
                np.zeros(0, np.float32),
                np.zeros((0, 2), np.int16),
            )
        return np.concatenate(qs), np.concatenate(ss), np.concatenate(vs).astype(np.int16)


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


def run_pipeline(
    pipeline: ObjectPipeline,
    image_dir: Path,
    names: list[str],
    objects_path: Path,
    overwrite: bool = False,
    detections: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> Path:
    """Process and store the named images, skipping those already in the store (resumable)."""
    from tqdm import tqdm

    done = set() if overwrite else io.names_in_store(objects_path)
    todo = [n for n in names if n not in done]
    if len(todo) < len(names):
        logger.info("Skipping %d images already in %s", len(names) - len(todo), objects_path)
    attrs = pipeline.attrs()
    for name in tqdm(todo, desc="objects", disable=len(todo) < 2):
        image = io.read_image(image_dir / name)
        boxes = scores = None
        if detections is not None:
            boxes, scores = detections.get(
                name, (np.zeros((0, 4), np.float32), np.zeros(0, np.float32))
            )
        out = pipeline.process(image, boxes, scores, name=name)
        write_objects(
            objects_path,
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
        )
    logger.info("Object store: %d images in %s", len(io.names_in_store(objects_path)), objects_path)
    return objects_path


def main(
    conf: Mapping[str, Any],
    image_dir: str | Path,
    export_dir: str | Path | None = None,
    image_list: str | Path | Iterable[str] | None = None,
    objects_path: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Run the object-store stage on a folder of images; returns the path of objects.h5."""
    image_dir = Path(image_dir)
    if objects_path is None:
        if export_dir is None:
            raise ValueError("Give export_dir or objects_path")
        objects_path = Path(export_dir) / (conf.get("output", "objects") + ".h5")
    objects_path = Path(objects_path)
    names = list_images(image_dir, image_list)
    logger.info(
        "Detecting objects in %d images with conf:\n%s", len(names), json.dumps(conf, default=str)
    )
    pipeline = ObjectPipeline(conf)
    return run_pipeline(pipeline, image_dir, names, objects_path, overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def plot_objects(
    image: np.ndarray | str | Path,
    objects: Mapping[str, np.ndarray] | str | Path,
    name: str | None = None,
    path: str | Path | None = None,
) -> Any:
    """Draw the boxes of one image coloured by source (O/OA/R/RA); save to path if given."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    if isinstance(image, (str, Path)):
        image = io.read_image(image)
    if isinstance(objects, (str, Path)):
        if name is None:
            raise ValueError("plot_objects: give the image name to read from the object store")
        objects = io.read_objects(objects, name)
    quads = np.asarray(objects["boxes"]).reshape(-1, 4, 2)
    src = np.asarray(objects.get("box_source", np.zeros(len(quads), np.uint8)))
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1)), dpi=100)
    ax.imshow(image)
    for q, s in zip(quads, src):
        colour = SOURCE_COLOURS[SOURCE_NAMES.get(int(s), "O")]
        ax.add_patch(Polygon(q, closed=True, fill=False, edgecolor=colour, linewidth=1.2))
    present = sorted({SOURCE_NAMES.get(int(s), "O") for s in src}, key=lambda k: io.BOX_SOURCES[k])
    handles = [
        Line2D(
            [0],
            [0],
            color=SOURCE_COLOURS[k],
            label=f"{k} ({int((src == io.BOX_SOURCES[k]).sum())})",
        )
        for k in present
    ]
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(f"{name or ''} {len(quads)} boxes".strip())
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(str(path))
        plt.close(fig)
    return fig


def benchmark(
    image: np.ndarray, conf: Mapping[str, Any], long_side: int | None = 1024
) -> dict[str, float]:
    """Per-stage wall and CPU seconds of one image (resized to long_side), after a warm-up run."""
    import cv2

    if long_side is not None:
        h, w = image.shape[:2]
        s = long_side / max(h, w)
        image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    pipe = ObjectPipeline(conf)
    pipe.process(image)  # warm-up: model loading, caches
    res: dict[str, float] = {}

    def timed(key: str, fn):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        res[f"{key}_wall"] = time.perf_counter() - w0
        res[f"{key}_cpu"] = time.process_time() - c0
        return out

    boxes, _ = timed("detect", lambda: pipe._detect(image))
    geom = timed("geometry", lambda: _geometry_fn("analyze_image")(image))
    timed("align", lambda: pipe._align(boxes, geom))
    rq = timed("rectified_detect", lambda: pipe._rectified(image, geom, "bench"))[0]
    dense = timed("dense_map", lambda: pipe.backbone(image))
    out = timed("total", lambda: pipe.process(image))
    timed("pooling", lambda: describe_boxes(image, out["boxes"], pipe.backbone, dense=dense))
    res.update(o_boxes=float(len(boxes)), r_boxes=float(len(rq)), boxes=float(len(out["boxes"])))
    res["detect_and_describe_cpu"] = res["detect_cpu"] + res["dense_map_cpu"] + res["pooling_cpu"]
    return res


def cli(argv: list[str] | None = None) -> Path | None:
    """ogul detect --images DIR --out OBJECTS.h5 [--conf NAME] [--weights PATH]."""
    parser = argparse.ArgumentParser(prog="ogul detect", description=__doc__.splitlines()[0])
    parser.add_argument("--images", "--image_dir", dest="image_dir", type=Path, required=True)
    parser.add_argument("--out", "--objects_path", dest="objects_path", type=Path)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--image-list", "--image_list", dest="image_list", type=Path)
    parser.add_argument("--conf", default="windownet-aliked", choices=list(confs))
    parser.add_argument("--weights", type=Path, default=None, help="box-descriptor weights file")
    parser.add_argument(
        "--detections",
        type=Path,
        default=None,
        help="import external detections (COCO JSON or text) instead of detecting",
    )
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument(
        "--benchmark", type=int, default=0, help="time the first N images (1024 px), write nothing"
    )
    args = parser.parse_args(argv)
    conf = copy.deepcopy(confs[args.conf])
    if args.weights is not None:
        conf["descriptor"]["weights"] = str(args.weights)
    if args.benchmark:
        import torch

        torch.set_num_threads(1)
        for name in list_images(args.image_dir, args.image_list)[: args.benchmark]:
            r = benchmark(io.read_image(args.image_dir / name), conf)
            print(name, " ".join(f"{k}={v:.3f}" for k, v in r.items()))
        return None
    if args.objects_path is None and args.export_dir is None:
        parser.error("give --out OBJECTS.h5 (or --export_dir)")
    if args.detections is not None:
        from .detection.external import import_detections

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
    )


if __name__ == "__main__":
    cli()
