"""HDF5 stores in hloc's layouts, with atomic per-item writes and clear errors."""

from __future__ import annotations

import contextlib
import json
import uuid
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

TMP_ROOT = "__ogul_tmp__"


class StoreError(RuntimeError):
    """An HDF5 store is unreadable, foreign, or lacks a requested item."""


IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def list_images(
    image_dir: str | Path, image_list: str | Path | Iterable[str] | None = None
) -> list[str]:
    """Image names relative to image_dir ('/'-joined, recursive, sorted) or from a list/file.

    Names of a list that are missing under image_dir raise an error naming them.
    """
    image_dir = Path(image_dir)
    if image_list is not None:
        if isinstance(image_list, (str, Path)):
            from .parsers import parse_image_list

            names = parse_image_list(image_list)
        else:
            names = [str(n) for n in image_list]
        missing = [n for n in names if not (image_dir / n).exists()]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} images of the list are missing under {image_dir}: {missing[:10]}"
            )
        return names
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image folder does not exist: {image_dir}")
    names = sorted(
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
    )
    if not names:
        raise ValueError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found under {image_dir}")
    return names


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as RGB (H×W×3) or grey (H×W) uint8, naming the file on failure."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Image does not exist: {path}")
    mode = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    image = cv2.imread(str(path), mode)
    if image is None or image.size == 0:
        raise ValueError(f"Cannot read image (corrupt or unsupported format): {path}")
    if not grayscale:
        image = image[..., ::-1].copy()
    return image


@contextlib.contextmanager
def open_h5(path: str | Path, mode: str = "r") -> Iterator[h5py.File]:
    """Open an HDF5 file; a corrupt or non-HDF5 file raises StoreError naming it."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise StoreError(f"HDF5 store does not exist: {path}")
    if mode in ("a", "r+") and path.exists() and not h5py.is_hdf5(str(path)):
        raise StoreError(f"Not an HDF5 file (corrupt or foreign): {path}")
    try:
        f = h5py.File(str(path), mode, libver="latest")
    except OSError as e:
        raise StoreError(f"Cannot open HDF5 store {path}: {e}") from e
    try:
        yield f
    finally:
        f.close()


def _clean_tmp(f: h5py.File) -> None:
    if TMP_ROOT in f:
        del f[TMP_ROOT]


def list_h5_names(path: str | Path) -> list[str]:
    """All leaf-group names (groups that hold datasets) in a store, '/'-joined."""
    names: list[str] = []
    with open_h5(path) as f:

        def visit(name: str, obj: Any) -> None:
            if name.startswith(TMP_ROOT):
                return
            if isinstance(obj, h5py.Dataset):
                parent = name.rsplit("/", 1)[0] if "/" in name else ""
                names.append(parent)

        f.visititems(visit)
    return sorted(set(names))


def write_group(
    path: str | Path,
    name: str,
    datasets: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    overwrite: bool = True,
) -> None:
    """Write one group completely or not at all (staged under a temp name, then moved)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open_h5(path, "a") as f:
        _clean_tmp(f)
        if name in f:
            if not overwrite:
                return
            del f[name]
        tmp = f"{TMP_ROOT}/{uuid.uuid4().hex}"
        grp = f.create_group(tmp)
        for key, value in datasets.items():
            grp.create_dataset(key, data=np.asarray(value))
        for key, value in (attrs or {}).items():
            grp.attrs[key] = value
        if "/" in name:
            f.require_group(name.rsplit("/", 1)[0])
        f.move(tmp, name)
        _clean_tmp(f)
        f.flush()


def names_in_store(path: str | Path) -> set[str]:
    """Names of complete items in a store (empty when the file does not exist)."""
    path = Path(path)
    if not path.exists():
        return set()
    return set(list_h5_names(path))


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's current pair key: names with '/' replaced by '-', joined by separator."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key, joined by '_'."""
    return names_to_pair(name0, name1, separator="_")


def find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Find a pair's key in an open matches file; returns (key, reversed)."""
    for key, rev in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if key in f and isinstance(f[key], h5py.Group) and "matches0" in f[key]:
            return key, rev
    raise StoreError(
        f"Pair ({name0}, {name1}) not found in matches file {f.filename} "
        "(tried both orders and both separators)"
    )


def pair_in_matches(path: str | Path, name0: str, name1: str) -> bool:
    """Whether the pair (either order, either separator) is present and complete."""
    path = Path(path)
    if not path.exists():
        return False
    with open_h5(path) as f:
        try:
            find_pair(f, name0, name1)
            return True
        except StoreError:
            return False


def _get_group(f: h5py.File, name: str, what: str) -> h5py.Group:
    if name not in f or not isinstance(f[name], h5py.Group):
        raise StoreError(f"Image '{name}' is missing from the {what} file {f.filename}")
    return f[name]


def get_keypoints(path: str | Path, name: str, return_uncertainty: bool = False):
    """Keypoints (N×2, hloc convention) of one image."""
    with open_h5(path) as f:
        grp = _get_group(f, name, "features")
        if "keypoints" not in grp:
            raise StoreError(f"Image '{name}' in {path} has no 'keypoints' dataset")
        kp = grp["keypoints"][()].astype(np.float64).reshape(-1, 2)
        unc = grp["keypoints"].attrs.get("uncertainty")
    if return_uncertainty:
        return kp, unc
    return kp


def read_features(path: str | Path, name: str) -> dict[str, np.ndarray]:
    """All datasets of one image group of a features file."""
    with open_h5(path) as f:
        grp = _get_group(f, name, "features")
        out = {k: grp[k][()] for k in grp.keys() if isinstance(grp[k], h5py.Dataset)}
    if "keypoints" not in out:
        raise StoreError(f"Image '{name}' in {path} has no 'keypoints' dataset")
    out["keypoints"] = out["keypoints"].reshape(-1, 2)
    if "descriptors" in out and out["descriptors"].ndim != 2:
        raise StoreError(f"Image '{name}' in {path}: descriptors must be D×N")
    return out


def get_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Match index pairs (M×2) and scores of a pair, whatever order it was stored in."""
    with open_h5(path) as f:
        key, rev = find_pair(f, name0, name1)
        matches0 = f[key]["matches0"][()].astype(np.int64)
        scores0 = (
            f[key]["matching_scores0"][()]
            if "matching_scores0" in f[key]
            else np.ones(len(matches0), np.float32)
        )
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    if rev:
        matches = np.flip(matches, -1).copy()
    return matches, scores0[idx].astype(np.float32)


def write_matches(
    path: str | Path,
    name0: str,
    name1: str,
    matches0: np.ndarray,
    scores0: np.ndarray,
    extra: Mapping[str, np.ndarray] | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> None:
    """Write one pair's matches0 (int32) and matching_scores0 atomically."""
    data = {
        "matches0": np.asarray(matches0, dtype=np.int32),
        "matching_scores0": np.asarray(scores0, dtype=np.float16),
    }
    for k, v in (extra or {}).items():
        data[k] = v
    write_group(path, names_to_pair(name0, name1), data, attrs)


def matches_to_matches0(matches: np.ndarray, scores: np.ndarray, n0: int):
    """Convert M×2 index pairs to hloc's matches0 (N0, -1 for unmatched) and scores."""
    matches0 = -np.ones(n0, np.int32)
    scores0 = np.zeros(n0, np.float32)
    if len(matches):
        matches0[matches[:, 0]] = matches[:, 1]
        scores0[matches[:, 0]] = scores
    return matches0, scores0


OBJECT_KEYS = (
    "boxes",
    "box_scores",
    "box_source",
    "box_descriptors",
    "vps",
    "vp_kinds",
    "box_vps",
    "box_plane",
)
BOX_SOURCES = {"O": 0, "OA": 1, "R": 2, "RA": 3}


def empty_objects(descriptor_dim: int = 0) -> dict[str, np.ndarray]:
    """The datasets of an image with no detections."""
    return {
        "boxes": np.zeros((0, 4, 2), np.float32),
        "box_scores": np.zeros((0,), np.float32),
        "box_source": np.zeros((0,), np.uint8),
        "box_descriptors": np.zeros((descriptor_dim, 0), np.float32),
        "vps": np.zeros((0, 3), np.float64),
        "vp_kinds": np.zeros((0,), np.int8),
        "box_vps": np.zeros((0, 2), np.int16),
        "box_plane": np.zeros((0,), np.int16),
    }


def read_objects(path: str | Path, name: str) -> dict[str, np.ndarray]:
    """Boxes, box descriptors and vanishing points of one image from an object store."""
    with open_h5(path) as f:
        grp = _get_group(f, name, "objects")
        if "boxes" not in grp:
            raise StoreError(
                f"Image '{name}' in {path} has no 'boxes' dataset (not an object store?)"
            )
        out = empty_objects()
        for k in OBJECT_KEYS:
            if k in grp:
                out[k] = grp[k][()]
        out["attrs"] = dict(grp.attrs)
    out["boxes"] = out["boxes"].reshape(-1, 4, 2).astype(np.float32)
    m = len(out["boxes"])
    if out["box_descriptors"].shape[-1] != m:
        raise StoreError(
            f"Image '{name}' in {path}: {m} boxes but box_descriptors has shape "
            f"{out['box_descriptors'].shape}"
        )
    return out


def json_attr(value: Any) -> str:
    """A conf value as the sorted JSON string stored in HDF5 attributes."""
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
        sources = np.array([BOX_SOURCES[str(s)] for s in sources], np.uint8)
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
        k: (v if isinstance(v, (str, int, float)) else json_attr(v))
        for k, v in (attrs or {}).items()
    }
    write_group(path, name, data, clean, overwrite=overwrite)
