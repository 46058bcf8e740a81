"""Extract local features of a folder of images into an hloc-layout features.h5."""

from __future__ import annotations

import argparse
import copy
import functools
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from tqdm import tqdm

from . import logger, parallel
from .config import presets
from .utils.base_model import dynamic_load, merge_confs
from .utils.colmap_output import colmap_output
from .utils.io import (
    InputError,
    StoreWriter,
    check_features,
    check_output_path,
    finite_keypoints,
    list_images,
    read_image,
)
from .utils.weights import add_weights_option

if TYPE_CHECKING:
    from .utils.base_model import BaseModel

# presets: the features of the one preset table (ogul_hloc/presets/features.yaml)
confs: dict[str, dict] = presets("features")


def load_image_tensor(
    path: Path, grayscale: bool, resize_max: int | None
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Read and resize an image; returns (tensor 1×C×H×W in [0,1], original size W,H, scale)."""
    image = read_image(path, grayscale=grayscale)
    h, w = image.shape[:2]
    scale = 1.0
    if resize_max and max(h, w) > resize_max:
        scale = resize_max / max(h, w)
        new = (max(1, round(w * scale)), max(1, round(h * scale)))
        image = cv2.resize(image, new, interpolation=cv2.INTER_AREA)
    arr = image.astype(np.float32) / 255.0
    tensor = torch.from_numpy(arr[None] if grayscale else arr.transpose(2, 0, 1).copy())[None]
    size_scale = np.array([w / image.shape[1], h / image.shape[0]], np.float32)
    return tensor, np.array([w, h]), size_scale


def build_extractor(conf: dict) -> BaseModel:
    """Instantiate the extractor of a conf."""
    model_conf = dict(conf["model"])
    name = model_conf.pop("name")
    return dynamic_load("ogul_hloc.extractors", name)(model_conf)


def resolve_weights(conf: dict, weights_dir: str | Path | None) -> dict:
    """Point the extractor's weights into weights_dir, as its class says (None: unchanged)."""
    if weights_dir:
        model_conf = dict(conf["model"])
        name = model_conf.pop("name")
        cls = dynamic_load("ogul_hloc.extractors", name)
        conf["model"].update(cls.resolve_weights(model_conf, weights_dir))
    return conf


def check_weights(conf: dict) -> None:
    """Fail now (one-line user error) when the extractor's weights are missing or offline."""
    model_conf = dict(conf["model"])
    cls = dynamic_load("ogul_hloc.extractors", model_conf.pop("name"))
    check = getattr(cls, "check_weights", None)
    if check is not None:
        check(model_conf)


# where the weights lie and where the model runs do not change the features
_CONF_IGNORED = ("weights", "device")


def features_fingerprint(conf: dict, as_half: bool) -> dict:
    """What a features store's items depend on: the resolved extractor conf and the dtype."""
    model_conf = dict(conf["model"])
    name = model_conf.pop("name")
    cls = dynamic_load("ogul_hloc.extractors", name)
    resolved = merge_confs(cls.default_conf, model_conf)
    resolved = {k: v for k, v in resolved.items() if k not in _CONF_IGNORED}
    return {
        "conf": {"model": {"name": name, **resolved}, "preprocessing": conf["preprocessing"]},
        "as_half": bool(as_half),
    }


def finish_prediction(
    name: str, pred: dict, size: np.ndarray, scale: np.ndarray, as_half: bool
) -> dict[str, np.ndarray]:
    """Rescale to the original image, drop NaN/Inf keypoints (counted), cast to store dtypes."""
    pred = {k: v[0].cpu().numpy() for k, v in pred.items()}
    check_features(name, pred, "the extractor's output")
    ok = finite_keypoints(pred)
    if not ok.all():
        logger.warning(
            "Image %s: dropped %d of %d keypoints with NaN/Inf coordinates or descriptors",
            name,
            int((~ok).sum()),
            len(ok),
        )
        for k in ("keypoints", "scores", "scales", "oris"):
            if k in pred:
                pred[k] = pred[k][ok]
        pred["descriptors"] = pred["descriptors"][:, ok]
    pred["keypoints"] = (pred["keypoints"] + 0.5) * scale[None] - 0.5
    if "scales" in pred:
        pred["scales"] = pred["scales"] * scale.mean()
    pred["image_size"] = size
    if as_half:  # keypoints stay float32, as in hloc
        for k in ("descriptors", "scores", "scales", "oris"):
            if k in pred and pred[k].dtype == np.float32:
                pred[k] = pred[k].astype(np.float16)
    return pred


def extract_image(model: BaseModel, image_dir: Path, name: str, pre: dict, as_half: bool) -> dict:
    """One image's store-ready features (``InputError`` when it cannot be read)."""
    image, size, scale = load_image_tensor(image_dir / name, pre["grayscale"], pre["resize_max"])
    return finish_prediction(name, model({"image": image}), size, scale, as_half)


def main(
    conf: dict,
    image_dir: str | Path,
    export_dir: str | Path | None = None,
    as_half: bool = True,
    image_list: str | Path | list[str] | None = None,
    feature_path: str | Path | None = None,
    overwrite: bool = False,
    verbose: bool = False,
    workers: int = 0,
    ray_address: str | None = None,
    ray: dict | None = None,
) -> Path:
    """Extract features of every image (or of image_list) into feature_path; resumable.

    Resuming a store written with another conf is refused (``overwrite=True`` replaces the
    whole store). Unreadable images are skipped and named in an error at the end.
    COLMAP's own log lines (pycolmap SIFT) are shown only when ``verbose``. ``workers`` N >= 1
    extracts on N Ray actors (``ray_address``, ``ray``: see ``match_features.main``).
    """
    opts = parallel.ray_options(workers, ray_address, ray)
    conf = merge_confs({"preprocessing": {"grayscale": False, "resize_max": None}}, conf)
    image_dir = Path(image_dir)
    if feature_path is None:
        if export_dir is None:
            raise ValueError("Give export_dir or feature_path")
        feature_path = Path(export_dir) / f"{conf['output']}.h5"
    feature_path = Path(feature_path)
    check_output_path(feature_path, {"images": image_dir, "image list": _as_path(image_list)})
    names = list_images(image_dir, image_list)
    fingerprint = features_fingerprint(conf, as_half)
    bad: list[str] = []
    with StoreWriter(feature_path, "features", fingerprint, overwrite) as store:
        done = store.done()
        todo = [n for n in names if n not in done]
        if not todo:
            logger.info("Skipping extraction: all %d images are in %s", len(names), feature_path)
            return feature_path
        logger.info(
            "Extracting %s features of %d images into %s",
            conf["model"]["name"],
            len(todo),
            feature_path,
        )
        if opts is not None:
            bad = _extract_parallel(conf, image_dir, todo, as_half, verbose, store, opts)
        else:
            with colmap_output(verbose):
                model = build_extractor(conf)
            pre = conf["preprocessing"]
            for name in tqdm(todo, desc="extract", unit="img"):
                try:
                    pred = extract_image(model, image_dir, name, pre, as_half)
                except InputError as e:
                    logger.error("%s", e)
                    bad.append(f"{name} ({e})")
                    continue
                store.write(name, pred)
    if bad:
        raise InputError(
            f"{len(bad)} of {len(todo)} images could not be read and have no features in "
            f"{feature_path}: {'; '.join(bad[:5])}" + (" ..." if len(bad) > 5 else "")
        )
    logger.info("Finished extraction into %s", feature_path)
    return feature_path


# images per Ray task
DEFAULT_CHUNK_IMAGES = 4


class ExtractWorker:
    """A Ray worker's payload: the extractor, built once on ``device`` (unless the conf names
    one); a chunk of image names → their store items, and the unreadable images."""

    def __init__(self, conf: dict, image_dir: Path, as_half: bool, verbose: bool, device: str):
        conf = copy.deepcopy(conf)
        if conf["model"].get("device") is None:
            conf["model"]["device"] = device
        with colmap_output(verbose):
            self.model = build_extractor(conf)
        self.pre, self.image_dir, self.as_half = conf["preprocessing"], image_dir, as_half

    def __call__(self, names: list[str]) -> dict:
        """{"items": [(name, prediction, None)], "bad": ["name (error)"]}."""
        items, bad = [], []
        for name in names:
            try:
                pred = extract_image(self.model, self.image_dir, name, self.pre, self.as_half)
            except InputError as e:
                bad.append(f"{name} ({e})")
                continue
            items.append((name, pred, None))
        return {"items": items, "bad": bad}


def _extract_parallel(
    conf: dict,
    image_dir: Path,
    todo: list[str],
    as_half: bool,
    verbose: bool,
    store: StoreWriter,
    opts: parallel.RayOptions,
) -> list[str]:
    """Extract on Ray workers; this process writes each chunk's items. The unreadable images."""
    factory = functools.partial(ExtractWorker, conf, image_dir, as_half, verbose)
    return parallel.run_image_chunks(factory, todo, opts, store, DEFAULT_CHUNK_IMAGES, "extract")


def _as_path(value: str | Path | list[str] | None) -> Path | None:
    return Path(value) if isinstance(value, (str, Path)) else None


def cli(argv: list[str] | None = None) -> Path:
    """Command line of the extraction stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="features .h5 path")
    p.add_argument("--conf", default="sift", choices=list(confs))
    add_weights_option(p)
    p.add_argument("--image-list", type=Path, default=None)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: cuda if any)")
    parallel.add_cli_options(p)
    args = p.parse_args(argv)
    conf = merge_confs(confs[args.conf], {})
    if args.weights_dir is not None:
        conf["model"]["weights"] = str(args.weights_dir)
    if args.device is not None:
        conf["model"]["device"] = args.device
    return main(
        conf,
        args.images,
        feature_path=args.out,
        image_list=args.image_list,
        overwrite=args.overwrite,
        **parallel.cli_kwargs(args),
    )
