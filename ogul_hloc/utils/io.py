"""HDF5 stores in hloc's layouts: crash-safe writes (utils.store), checked reads, clear errors."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from .. import logger
from .classes import BOX_CLASSES, WINDOW
from .store import LEGACY_TMP, StoreError, StoreLocked, StoreReader, StoreWriter, store_id

__all__ = ["StoreError", "StoreLocked", "StoreReader", "StoreWriter", "store_id", "InputError"]

TMP_ROOT = LEGACY_TMP


class InputError(ValueError):
    """Bad user input (an image, a name, a pair, a path); the message names it."""


IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


# --------------------------------------------------------------------------------------------
# Images and names
# --------------------------------------------------------------------------------------------


def image_name_problem(name: str) -> str | None:
    """Why an image name cannot be stored and paired (None when it can)."""
    if not name:
        return "empty name"
    if any(c.isspace() for c in name):
        return "whitespace (a pairs file splits on it)"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":") or name.startswith("\\"):
        return "absolute path (names are relative to the image folder)"
    parts = name.split("/")
    if ".." in parts:
        return "'..' (names must stay inside the image folder)"
    if "" in parts or "." in parts:
        return "empty or '.' path component (not a normalised relative path)"
    if "\\" in name:
        return "backslash (use '/' between folders)"
    return None


def check_image_names(names: Iterable[str], source: str) -> None:
    """Refuse image names with whitespace, '..', absolute or unnormalised paths, naming them."""
    bad = [(n, why) for n in names if (why := image_name_problem(n)) is not None]
    if bad:
        shown = "; ".join(f"{n!r}: {why}" for n, why in bad[:5])
        more = f" (+{len(bad) - 5} more)" if len(bad) > 5 else ""
        raise InputError(f"{len(bad)} image names from {source} are refused: {shown}{more}")


def list_images(
    image_dir: str | Path, image_list: str | Path | Iterable[str] | None = None
) -> list[str]:
    """Image names relative to image_dir ('/'-joined, recursive, sorted) or from a list/file.

    Names of a list that are missing under image_dir raise an error naming them; names with
    whitespace, '..' or absolute paths are refused (``check_image_names``).
    """
    image_dir = Path(image_dir)
    if image_list is not None:
        if isinstance(image_list, (str, Path)):
            from .parsers import parse_image_list

            names = parse_image_list(image_list)
            source = str(image_list)
        else:
            names = [str(n) for n in image_list]
            source = "the image list"
        check_image_names(names, source)
        missing = [n for n in names if not (image_dir / n).is_file()]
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
        raise InputError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found under {image_dir}")
    check_image_names(names, str(image_dir))
    return names


def _jpeg_problem(data: bytes) -> str | None:
    """Why JPEG bytes are incomplete (no end-of-image marker after the scan), else None."""
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return "corrupt marker structure"
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker == 0xD9:
            return "no image data before the end-of-image marker"
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker == 0xDA:  # start of scan: entropy-coded data follows, 0xFF is stuffed
            if data.find(b"\xff\xd9", pos + 2 + length) < 0:
                return "truncated (no end-of-image marker)"
            return None
        pos += 2 + length
    return "truncated (ends before the image data)"


def image_problem(data: bytes, suffix: str) -> str | None:
    """Why the bytes of an image file cannot be trusted (truncated or corrupt), else None."""
    if not data:
        return "empty file"
    if data[:2] == b"\xff\xd8":
        return _jpeg_problem(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if data.rfind(b"IEND") < data.rfind(b"IDAT"):
            return "truncated PNG (no IEND chunk after the image data)"
        return None
    if suffix.lower() in (".jpg", ".jpeg", ".png"):
        return f"not a {suffix.lstrip('.').upper()} file (wrong signature)"
    return None


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as RGB (H×W×3) or grey (H×W) uint8; corrupt or truncated files are named."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Image does not exist: {path}")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"Cannot read image {path}: {e}") from e
    problem = image_problem(data, path.suffix)
    if problem is not None:
        raise InputError(f"Cannot read image {path}: {problem}")
    mode = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), mode)
    except cv2.error as e:
        raise InputError(f"Cannot read image {path}: OpenCV: {str(e).strip()}") from e
    if image is None or image.size == 0:
        raise InputError(f"Cannot read image (corrupt or unsupported format): {path}")
    if not grayscale:
        image = image[..., ::-1].copy()
    return image


def check_output_path(output: str | Path, inputs: Mapping[str, str | Path | None]) -> None:
    """Refuse an output path that is one of the inputs (same file or folder), naming both."""
    out = Path(output).expanduser().resolve()
    for label, path in inputs.items():
        if path is None:
            continue
        p = Path(path).expanduser().resolve()
        same = out == p
        if not same and out.exists() and p.exists():
            try:
                same = out.samefile(p)
            except OSError:
                same = False
        if same:
            raise InputError(
                f"The output {output} is also the input {label} ({path}); give another output path"
            )


# --------------------------------------------------------------------------------------------
# Stores: reading
# --------------------------------------------------------------------------------------------


def open_h5(path: str | Path, mode: str = "r") -> StoreReader:
    """Open a store read-only (main file + complete journal items); errors name the file.

    Writes go through :class:`StoreWriter` (or :func:`write_group` for one item).
    """
    if mode != "r":
        raise ValueError("open_h5 opens stores read-only; write with StoreWriter / write_group")
    return StoreReader(path)


def list_h5_names(path: str | Path) -> list[str]:
    """All complete item names (groups that hold datasets) in a store, '/'-joined, sorted."""
    with StoreReader(path) as r:
        return sorted(r.names())


def names_in_store(path: str | Path) -> set[str]:
    """Names of complete items in a store (empty when the file does not exist)."""
    path = Path(path)
    if not path.exists():
        return set()
    with StoreReader(path) as r:
        return r.names()


def store_fingerprint(path: str | Path) -> dict | None:
    """The fingerprint a store was written with (None when it has none)."""
    with StoreReader(path) as r:
        return None if r.meta is None else r.meta.get("fingerprint")


def write_group(
    path: str | Path,
    name: str,
    datasets: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    overwrite: bool = True,
) -> None:
    """Write one item completely or not at all (a one-item, unchecked :class:`StoreWriter`).

    For many items open one ``StoreWriter`` (each call here commits the whole store).
    """
    with StoreWriter(path, wait_s=60.0) as w:
        if not overwrite and name in w:
            return
        w.write(name, datasets, attrs)


# --------------------------------------------------------------------------------------------
# Pair keys
# --------------------------------------------------------------------------------------------


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's current pair key: names with '/' replaced by '-', joined by separator."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key, joined by '_'."""
    return names_to_pair(name0, name1, separator="_")


def _stored_names(group: Any) -> tuple[str, str] | None:
    a, b = group.attrs.get("name0"), group.attrs.get("name1")
    if a is None or b is None:
        return None
    return (
        a.decode() if isinstance(a, bytes) else str(a),
        b.decode() if isinstance(b, bytes) else str(b),
    )


def find_pair(f: Any, name0: str, name1: str) -> tuple[str, bool]:
    """Find a pair's key in an open matches file; returns (key, reversed).

    Tries hloc's keys in both orders and with both separators; a group that records other
    real names (``name0`` / ``name1`` attributes: another pair with the same hloc key) is
    not this pair.
    """
    collided = None
    for key, rev in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if key not in f:
            continue
        grp = f[key]
        if not hasattr(grp, "keys") or "matches0" not in grp:
            continue
        stored = _stored_names(grp)
        if stored is not None:
            if stored == (name0, name1):
                return key, False
            if stored == (name1, name0):
                return key, True
            collided = (key, stored)
            continue
        return key, rev
    extra = ""
    if collided is not None:
        extra = f"; key '{collided[0]}' holds the pair {collided[1]} (same hloc key)"
    raise StoreError(
        f"Pair ({name0}, {name1}) not found in matches file {f.filename} "
        f"(tried both orders and both separators{extra})"
    )


def pair_in_matches(path: str | Path, name0: str, name1: str) -> bool:
    """Whether the pair (either order, either separator) is present and complete."""
    path = Path(path)
    if not path.exists():
        return False
    with StoreReader(path) as f:
        try:
            find_pair(f, name0, name1)
            return True
        except StoreError:
            return False


def check_pair_collisions(pairs: Iterable[tuple[str, str]], source: str = "the pairs") -> None:
    """Refuse two different pairs that share an hloc key ('/' in names becomes '-')."""
    owner: dict[tuple[str, str], tuple[str, str]] = {}
    for a, b in pairs:
        key = tuple(sorted((a.replace("/", "-"), b.replace("/", "-"))))
        real = tuple(sorted((a, b)))
        prev = owner.setdefault(key, real)
        if prev != real:
            raise InputError(
                f"{source}: pairs {prev} and ({a}, {b}) map to the same hloc key "
                f"'{names_to_pair(a, b)}' (hloc replaces '/' in names by '-'); rename one image"
            )


# --------------------------------------------------------------------------------------------
# Features
# --------------------------------------------------------------------------------------------


def _get_group(f: Any, name: str, what: str) -> Any:
    if name not in f or not hasattr(f[name], "keys"):
        raise StoreError(f"Image '{name}' is missing from the {what} file {f.filename}")
    return f[name]


def get_keypoints(
    path: str | Path, name: str, return_uncertainty: bool = False
) -> np.ndarray | tuple[np.ndarray, float | None]:
    """Keypoints (N×2, hloc convention) of one image."""
    with StoreReader(path) as f:
        grp = _get_group(f, name, "features")
        if "keypoints" not in grp:
            raise StoreError(f"Image '{name}' in {path} has no 'keypoints' dataset")
        kp = np.asarray(grp["keypoints"][()]).astype(np.float64).reshape(-1, 2)
        unc = getattr(grp["keypoints"], "attrs", {}).get("uncertainty")
    if return_uncertainty:
        return kp, unc
    return kp


def check_features(name: str, feats: Mapping[str, np.ndarray], where: str) -> None:
    """Refuse features whose keypoints, descriptors and scores disagree in count or shape."""
    kp = np.asarray(feats["keypoints"])
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise StoreError(f"Image '{name}' in {where}: keypoints have shape {kp.shape}, want N×2")
    n = len(kp)
    desc = feats.get("descriptors")
    if desc is not None:
        desc = np.asarray(desc)
        if desc.ndim != 2:
            raise StoreError(f"Image '{name}' in {where}: descriptors must be D×N")
        if desc.shape[1] != n:
            raise StoreError(
                f"Image '{name}' in {where}: {n} keypoints but {desc.shape[1]} descriptors "
                f"(descriptors have shape {desc.shape}, want D×{n})"
            )
    for key in ("scores", "scales", "oris"):
        if key in feats and np.asarray(feats[key]).reshape(-1).shape[0] != n:
            raise StoreError(
                f"Image '{name}' in {where}: {n} keypoints but {key} has "
                f"{np.asarray(feats[key]).size} entries"
            )


def finite_keypoints(feats: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N,) mask of keypoints whose coordinates and descriptor are finite."""
    ok = np.isfinite(np.asarray(feats["keypoints"], np.float64)).all(1)
    if "descriptors" in feats:
        ok &= np.isfinite(np.asarray(feats["descriptors"], np.float32)).all(0)
    return ok


def read_features(path: str | Path, name: str) -> dict[str, np.ndarray]:
    """All datasets of one image group of a features file (shapes and counts checked)."""
    with StoreReader(path) as f:
        grp = _get_group(f, name, "features")
        out = {k: np.asarray(grp[k][()]) for k in grp.keys() if _is_dataset(grp, k)}
    if "keypoints" not in out:
        raise StoreError(f"Image '{name}' in {path} has no 'keypoints' dataset")
    if out["keypoints"].ndim == 1 and out["keypoints"].size % 2 == 0:
        out["keypoints"] = out["keypoints"].reshape(-1, 2)
    check_features(name, out, str(path))
    return out


def _is_dataset(grp: Any, key: str) -> bool:
    return not isinstance(grp, h5py.Group) or isinstance(grp[key], h5py.Dataset)


# --------------------------------------------------------------------------------------------
# Matches
# --------------------------------------------------------------------------------------------


def get_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Match index pairs (M×2) and scores of a pair, whatever order it was stored in."""
    with StoreReader(path) as f:
        key, rev = find_pair(f, name0, name1)
        matches0 = np.asarray(f[key]["matches0"][()]).astype(np.int64)
        scores0 = (
            np.asarray(f[key]["matching_scores0"][()])
            if "matching_scores0" in f[key]
            else np.ones(len(matches0), np.float32)
        )
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    if rev:
        matches = np.flip(matches, -1).copy()
    return matches, scores0[idx].astype(np.float32)


def matches_item(
    name0: str,
    name1: str,
    matches0: np.ndarray,
    scores0: np.ndarray,
    extra: Mapping[str, np.ndarray] | None = None,
) -> tuple[str, dict[str, np.ndarray], dict[str, str]]:
    """(hloc key, datasets, attrs) of one pair: matches0 int32, scores float16, real names."""
    data = {
        "matches0": np.asarray(matches0, dtype=np.int32),
        "matching_scores0": np.asarray(scores0, dtype=np.float16),
    }
    for k, v in (extra or {}).items():
        data[k] = np.asarray(v)
    return names_to_pair(name0, name1), data, {"name0": name0, "name1": name1}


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
    key, data, names = matches_item(name0, name1, matches0, scores0, extra)
    write_group(path, key, data, {**names, **(attrs or {})})


def matches_to_matches0(
    matches: np.ndarray, scores: np.ndarray, n0: int
) -> tuple[np.ndarray, np.ndarray]:
    """Convert M×2 index pairs to hloc's matches0 (N0, -1 for unmatched) and scores."""
    matches0 = -np.ones(n0, np.int32)
    scores0 = np.zeros(n0, np.float32)
    if len(matches):
        matches0[matches[:, 0]] = matches[:, 1]
        scores0[matches[:, 0]] = scores
    return matches0, scores0


# --------------------------------------------------------------------------------------------
# Objects
# --------------------------------------------------------------------------------------------

OBJECT_KEYS = (
    "boxes",
    "box_scores",
    "box_source",
    "box_descriptors",
    "vps",
    "vp_kinds",
    "box_vps",
    "box_plane",
    "box_class",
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
        "box_class": np.zeros((0,), np.int8),
    }


def read_objects(path: str | Path, name: str) -> dict[str, np.ndarray]:
    """Boxes, box descriptors and vanishing points of one image from an object store.

    Boxes, box descriptors or VPs with NaN/Inf (which ``ogul detect`` never writes) are
    refused with an error naming the image and the store. A store written before object
    classes (no ``box_class``) reads as windows only.
    """
    with StoreReader(path) as f:
        grp = _get_group(f, name, "objects")
        present = set(grp)  # its names listed once (each ``in`` asks HDF5 again)
        if "boxes" not in present:
            raise StoreError(
                f"Image '{name}' in {path} has no 'boxes' dataset (not an object store?)"
            )
        out = empty_objects()
        for k in OBJECT_KEYS:
            if k in present:
                out[k] = np.asarray(grp[k][()])
        has_class = "box_class" in present
        out["attrs"] = dict(grp.attrs)
    boxes = out["boxes"]
    if boxes.size % 8:
        raise StoreError(f"Image '{name}' in {path}: boxes have shape {boxes.shape}, want M×4×2")
    out["boxes"] = boxes.reshape(-1, 4, 2).astype(np.float32)
    m = len(out["boxes"])
    if out["box_descriptors"].ndim != 2 or out["box_descriptors"].shape[-1] != m:
        raise StoreError(
            f"Image '{name}' in {path}: {m} boxes but box_descriptors has shape "
            f"{out['box_descriptors'].shape}"
        )
    if not has_class:
        out["box_class"] = np.full(m, WINDOW, np.int8)  # older stores: windows only
    cls = np.asarray(out["box_class"]).reshape(-1)
    if len(cls) != m or (m and (cls.min() < 0 or cls.max() >= len(BOX_CLASSES))):
        raise StoreError(
            f"Image '{name}' in {path}: box_class must hold one of 0..{len(BOX_CLASSES) - 1} "
            f"({', '.join(BOX_CLASSES)}) per box; got {len(cls)} values for {m} boxes"
        )
    out["box_class"] = cls.astype(np.int8)
    for key, axis, what in (
        ("boxes", (1, 2), "boxes with NaN/Inf corners"),
        ("box_descriptors", 0, "boxes with NaN/Inf descriptors"),
        ("vps", 1, "vanishing points with NaN/Inf"),
    ):
        arr = np.asarray(out[key], np.float64)
        if arr.size and not np.isfinite(arr).all():
            n_bad = int((~np.isfinite(arr).all(axis)).sum())
            raise StoreError(
                f"Image '{name}' in {path}: {n_bad} {what} (ogul detect never writes them; "
                "re-run it on this image)"
            )
    return out


def json_attr(value: Any) -> str:
    """A conf value as the sorted JSON string stored in HDF5 attributes."""
    return json.dumps(value, sort_keys=True, default=str)


def _finite_objects(
    name: str,
    quads: np.ndarray,
    scores: np.ndarray,
    sources: np.ndarray,
    descriptors: np.ndarray,
    box_vps: np.ndarray,
    box_plane: np.ndarray,
    vps: np.ndarray,
    kinds: np.ndarray,
    box_class: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Drop boxes and VPs holding NaN/Inf (warnings count them; box VP ids follow the VPs)."""
    m = len(quads)
    ok = np.isfinite(quads).all((1, 2)) & np.isfinite(scores) & np.isfinite(descriptors).all(0)
    if not ok.all():
        logger.warning(
            "Objects of '%s': dropped %d of %d boxes with NaN/Inf corners, score or descriptor",
            name,
            int((~ok).sum()),
            m,
        )
        quads, scores, sources = quads[ok], scores[ok], sources[ok]
        descriptors, box_vps, box_plane = descriptors[:, ok], box_vps[ok], box_plane[ok]
        box_class = box_class[ok]
    vp_ok = np.isfinite(vps).all(1)
    if not vp_ok.all():
        logger.warning("Objects of '%s': dropped %d VPs with NaN/Inf", name, int((~vp_ok).sum()))
        remap = -np.ones(len(vps) + 1, np.int16)
        remap[np.nonzero(vp_ok)[0]] = np.arange(int(vp_ok.sum()))
        box_vps = np.where(box_vps >= 0, remap[np.clip(box_vps, 0, len(vps))], -1)
        box_plane = np.where(box_plane >= 0, remap[np.clip(box_plane, 0, len(vps))], -1)
        vps, kinds = vps[vp_ok], kinds[vp_ok]
    return quads, scores, sources, descriptors, box_vps, box_plane, vps, kinds, box_class


def objects_item(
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
    box_class: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Validate and cast one image's objects to the docs/design.md dtypes: (datasets, attrs).

    Boxes whose corners, score or descriptor are NaN/Inf are dropped with a warning that
    counts them; VPs with NaN/Inf are dropped (and the boxes' VP ids that pointed to them).
    ``box_class`` (M,) indexes ``utils.classes.BOX_CLASSES`` (None: all windows).
    """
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
    box_class = (
        np.full(m, WINDOW, np.int64) if box_class is None else np.asarray(box_class).reshape(-1)
    )
    for key, arr in (
        ("box_scores", scores),
        ("box_source", sources),
        ("box_vps", box_vps),
        ("box_plane", box_plane),
        ("box_class", box_class),
    ):
        if len(arr) != m:
            raise InputError(f"Objects of '{name}': {m} boxes but {key} has {len(arr)} entries")
    if descriptors.shape[1] != m:
        raise InputError(
            f"Objects of '{name}': {m} boxes but descriptors have shape "
            f"{descriptors.shape} (want D×M)"
        )
    if len(vp_kinds) != len(vps):
        raise InputError(f"Objects of '{name}': {len(vps)} VPs but {len(vp_kinds)} VP kinds")
    if m and (sources > 3).any():
        raise InputError(f"Objects of '{name}': box_source must be in 0..3 (O, OA, R, RA)")
    if m and (box_class.min() < 0 or box_class.max() >= len(BOX_CLASSES)):
        raise InputError(
            f"Objects of '{name}': box_class must be in 0..{len(BOX_CLASSES) - 1} "
            f"({', '.join(BOX_CLASSES)})"
        )
    box_vps, box_plane = box_vps.astype(np.int16), box_plane.astype(np.int16)
    box_class = box_class.astype(np.int8)
    quads, scores, sources, descriptors, box_vps, box_plane, vps, vp_kinds, box_class = (
        _finite_objects(
            name, quads, scores, sources, descriptors, box_vps, box_plane, vps, vp_kinds, box_class
        )
    )
    data = {
        "boxes": quads,
        "box_scores": scores,
        "box_source": sources,
        "box_descriptors": descriptors,
        "vps": vps,
        "vp_kinds": np.asarray(vp_kinds).astype(np.int8),
        "box_vps": box_vps.astype(np.int16),
        "box_plane": box_plane.astype(np.int16),
        "box_class": box_class.astype(np.int8),
    }
    clean = {
        k: (v if isinstance(v, (str, int, float)) else json_attr(v))
        for k, v in (attrs or {}).items()
    }
    return data, clean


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
    box_class: np.ndarray | None = None,
) -> None:
    """Validate, cast to the docs/design.md dtypes and write one image's objects atomically."""
    data, clean = objects_item(
        name,
        quads,
        scores,
        sources,
        descriptors,
        vps,
        vp_kinds,
        box_vps,
        box_plane,
        attrs,
        box_class=box_class,
    )
    write_group(path, name, data, clean, overwrite=overwrite)
