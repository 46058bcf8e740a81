"""Match the local features of a list of image pairs into an hloc-layout matches.h5."""

from __future__ import annotations

import argparse
import copy
import functools
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from . import logger, parallel
from .config import presets
from .utils.base_model import dynamic_load, merge_confs
from .utils.io import (
    InputError,
    StoreError,
    StoreReader,
    StoreWriter,
    check_output_path,
    check_pair_collisions,
    finite_keypoints,
    matches_item,
    names_in_store,
    names_to_pair,
    read_features,
    store_id,
)
from .utils.lru import ByteLRU
from .utils.parsers import parse_pairs

if TYPE_CHECKING:
    from .utils.base_model import BaseModel

# presets: the matchers of the one preset table (ogul_hloc/presets/matchers.yaml)
confs: dict[str, dict] = presets("matchers")


# per-process (per-worker) bound of each view of the feature cache
DEFAULT_CACHE_BYTES = 256 << 20


class FeatureCache:
    """An LRU cache of per-image feature dicts read from features files, bounded in bytes.

    Each view (``get``: as stored, ``get_finite``: finite keypoints) keeps at most ``size``
    images and ``max_bytes`` bytes of arrays, the least recently used going first. Keypoints
    whose coordinates or descriptor are NaN/Inf are left unmatched: ``get_finite`` returns the
    finite ones and their indices in the store, with one warning per image that counts them.
    ``reads`` counts the images read from the stores (cache misses).
    """

    def __init__(self, size: int = 64, max_bytes: int | None = DEFAULT_CACHE_BYTES):
        self.items = ByteLRU(size, max_bytes)
        self.raw = ByteLRU(size, max_bytes)
        self.warned: set[tuple[str, str]] = set()
        self.reads = 0

    def get(self, path: Path, name: str) -> dict:
        """Features of one image (cached), all keypoints included."""
        key = (str(path), name)
        if key in self.raw:
            return self.raw.get(key)
        feats = read_features(path, name)
        self.reads += 1
        self.raw.put(key, feats)
        return feats

    def get_finite(self, path: Path, name: str) -> tuple[dict, np.ndarray | None, int]:
        """(finite features, their store indices or None when all are finite, N in the store)."""
        key = (str(path), name)
        if key in self.items:
            return self.items.get(key)
        feats = read_features(path, name)
        self.reads += 1
        n = len(feats["keypoints"])
        ok = finite_keypoints(feats)
        idx = None
        if not ok.all():
            idx = np.nonzero(ok)[0]
            feats = _subset(feats, ok)
            if key not in self.warned:
                self.warned.add(key)
                logger.warning(
                    "Image %s in %s: %d of %d keypoints have NaN/Inf coordinates or descriptors; "
                    "they are left unmatched",
                    name,
                    path,
                    n - len(idx),
                    n,
                )
        value = (feats, idx, n)
        self.items.put(key, value)
        return value


_PER_KEYPOINT = ("keypoints", "scores", "scales", "oris")


def _subset(feats: dict, ok: np.ndarray) -> dict:
    """The features of the keypoints in the mask ok (descriptors are D×N)."""
    out = dict(feats)
    for k in _PER_KEYPOINT:
        if k in out:
            out[k] = out[k][ok]
    if "descriptors" in out:
        out["descriptors"] = out["descriptors"][:, ok]
    return out


def _to_store_indices(
    m0: np.ndarray,
    s0: np.ndarray,
    diag: dict[str, np.ndarray],
    idx0: np.ndarray | None,
    idx1: np.ndarray | None,
    n0: int,
    fills: Mapping[str, float],
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """matches0 / scores / per-keypoint diagnostics of subsets mapped back to store indices."""
    if idx1 is not None and len(idx1) == 0:
        m0 = np.full_like(m0, -1)
    elif idx1 is not None:
        m0 = np.where(m0 >= 0, idx1[np.clip(m0, 0, len(idx1) - 1)], -1).astype(np.int32)
    if idx0 is None:
        return m0, s0, diag
    full_m, full_s = -np.ones(n0, np.int32), np.zeros(n0, np.float32)
    full_m[idx0], full_s[idx0] = m0, s0
    diag = dict(diag)
    for k, fill in fills.items():
        if k in diag and len(diag[k]) == len(idx0):
            v = np.full(n0, fill, np.asarray(diag[k]).dtype)
            v[idx0] = diag[k]
            diag[k] = v
    return full_m, full_s, diag


def matcher_class(conf: dict) -> type:
    """The matcher class of a conf: ``model.name`` is a module of ``ogul_hloc.matchers`` or a
    dotted import path (``package.module`` or ``package.module.Class``)."""
    return dynamic_load("ogul_hloc.matchers", conf["model"]["name"])


def build_matcher(conf: dict) -> BaseModel:
    """Instantiate the matcher of a conf (selected by conf['model']['name'])."""
    model_conf = dict(conf["model"])
    model_conf.pop("name")
    return matcher_class(conf)(model_conf)


def make_data(feats0: dict, feats1: dict, name0: str, name1: str) -> dict:
    """The data dict a matcher's forward receives (batch size 1, hloc layout)."""
    data: dict = {"name0": name0, "name1": name1}
    for i, feats in enumerate((feats0, feats1)):
        for k, v in feats.items():
            t = torch.from_numpy(
                np.asarray(v).astype(np.float32 if v.dtype.kind == "f" else v.dtype)
            )
            data[f"{k}{i}"] = t[None]
        if f"descriptors{i}" not in data:
            raise StoreError(f"Image '{(name0, name1)[i]}' has no descriptors")
    return data


# where a store lives does not change the matches (its identity is in the inputs), nor where
# the matcher runs
_CONF_IGNORED = ("objects", "device")


def conf_fingerprint(model_conf: dict) -> str:
    """JSON of a matcher's resolved conf (defaults included), as stored in the matches file."""
    c = {k: v for k, v in dict(model_conf).items() if k not in _CONF_IGNORED}
    if c.get("images") is not None:  # whether images are used changes the matches, not where
        c["images"] = True
    return json.dumps(c, sort_keys=True, default=str)


def matches_fingerprint(
    model_conf: dict, features_q: Path, features_r: Path, objects: str | Path | None
) -> dict:
    """What a matches store's pairs depend on: the matcher conf and the input stores' ids."""
    inputs = {"features": store_id(features_q)}
    if features_r != features_q:
        inputs["features_ref"] = store_id(features_r)
    if objects is not None:
        if not Path(objects).exists():
            raise FileNotFoundError(f"Object store does not exist: {objects}")
        inputs["objects"] = store_id(objects)
    for label, sid in inputs.items():
        if sid is None:
            logger.warning(
                "The %s store has no store id (written by another tool or an older ogul-hloc): "
                "resuming cannot check that it is the same store",
                label,
            )
    return {"conf": json.loads(conf_fingerprint(model_conf)), "inputs": inputs}


def find_unique_new_pairs(
    pairs: list[tuple[str, str]], match_path: Path | None, overwrite: bool
) -> list[tuple[str, str]]:
    """Drop duplicate pairs (either order) and pairs already in the matches file.

    Two pairs that share an hloc key, in the list or with a stored pair (whose real names
    are in its ``name0`` / ``name1`` attributes), are refused with an error naming both.
    """
    seen: set[tuple[str, str]] = set()
    unique = []
    for a, b in pairs:
        if (a, b) in seen or (b, a) in seen:
            continue
        seen.add((a, b))
        unique.append((a, b))
    check_pair_collisions(unique, "pairs")
    if overwrite or match_path is None or not match_path.exists():
        return unique
    out = []
    with StoreReader(match_path) as f:
        done = f.names()
        for a, b in unique:
            key = next((k for k in (names_to_pair(a, b), names_to_pair(b, a)) if k in done), None)
            if key is None:
                out.append((a, b))
                continue
            attrs = f[key].attrs
            stored = (attrs.get("name0"), attrs.get("name1"))
            if stored[0] is not None and {str(stored[0]), str(stored[1])} != {a, b}:
                raise InputError(
                    f"Pair ({a}, {b}) has the hloc key '{key}' of the pair {stored} already in "
                    f"{match_path} (hloc replaces '/' in names by '-'); rename one image"
                )
    return out


def _check_inputs(
    pairs: Path, pair_list: list[tuple[str, str]], features_q: Path, features_r: Path
) -> None:
    """Every image of every pair is in its features file (errors give the line)."""
    names_q = names_in_store(features_q)
    if not features_q.exists():
        raise FileNotFoundError(f"Features file does not exist: {features_q}")
    if not features_r.exists():
        raise FileNotFoundError(f"Features file does not exist: {features_r}")
    names_r = names_q if features_r == features_q else names_in_store(features_r)
    for a, b in pair_list:
        for name, present, path in ((a, names_q, features_q), (b, names_r, features_r)):
            if name not in present:
                lines = pairs.read_text().splitlines()
                lineno = next(
                    (i + 1 for i, ln in enumerate(lines) if ln.split()[:2] == [a, b]), "?"
                )
                raise StoreError(
                    f"{pairs}:{lineno}: pair ({a}, {b}): image '{name}' is missing from the "
                    f"features file {path}"
                )


def match_pair(
    model: BaseModel, cache: FeatureCache, fq: Path, fr: Path, a: str, b: str
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """matches0, scores0 and diagnostics of one pair, in the stores' keypoint indices."""
    f0, idx0, n0 = cache.get_finite(fq, a)
    f1, idx1, _ = cache.get_finite(fr, b)
    for feats, name, path in ((f0, a, fq), (f1, b, fr)):
        if "descriptors" not in feats:
            raise StoreError(f"Image '{name}' in {path} has no descriptors")
    d0, d1 = f0["descriptors"].shape[0], f1["descriptors"].shape[0]
    if d0 != d1 and len(f0["keypoints"]) and len(f1["keypoints"]):
        raise InputError(
            f"Pair ({a}, {b}): descriptors of dimension {d0} ({fq}) and {d1} ({fr}) "
            "cannot be matched"
        )
    data = make_data(f0, f1, a, b)
    try:
        pred = model(data)
    except (InputError, StoreError):
        raise
    except Exception as e:
        raise RuntimeError(f"Matching failed on pair ({a}, {b}): {e}") from e
    m0 = pred["matches0"][0].cpu().numpy().astype(np.int32)
    s0 = pred["matching_scores0"][0].cpu().numpy().astype(np.float32)
    diag = {}
    for k, v in (pred.get("diagnostics") or {}).items():
        diag[k] = np.asarray(v)
    fills = getattr(model, "keypoint_diagnostics", {})
    m0, s0, diag = _to_store_indices(m0, s0, diag, idx0, idx1, n0, fills)
    extra = {(f"ogul_{k}" if not k.startswith("ogul_") else k): v for k, v in diag.items()}
    return m0, s0, extra


def main(
    conf: dict,
    pairs: str | Path,
    features: str | Path,
    export_dir: str | Path | None = None,
    matches: str | Path | None = None,
    features_ref: str | Path | None = None,
    overwrite: bool = False,
    workers: int = 0,
    ray_address: str | None = None,
    ray: dict | None = None,
) -> Path:
    """Match every pair of a pairs file and write matches0/matching_scores0 per pair.

    Resuming a matches file written with another matcher conf or other input stores is
    refused, naming the differing keys; ``overwrite=True`` replaces the whole store.
    ``workers`` N >= 1 matches on N Ray actors (``ray_address``: None starts a local Ray,
    ``auto`` joins a cluster; ``ray``: more ``parallel.RayOptions``); this process still
    writes the one store, item for item as the single-process path.
    """
    opts = parallel.ray_options(workers, ray_address, ray)
    pairs = Path(pairs)
    if isinstance(features, Path) or Path(str(features)).suffix == ".h5":
        features_q = Path(features)
        if matches is None:
            raise ValueError("Give the matches path when features is a path")
    else:
        if export_dir is None:
            raise ValueError("Give export_dir when features is a name")
        features_q = Path(export_dir) / f"{features}.h5"
        if matches is None:
            matches = Path(export_dir) / f"{features}_{conf['output']}_{pairs.stem}.h5"
    features_r = Path(features_ref) if features_ref is not None else features_q
    matches = Path(matches)
    objects = conf["model"].get("objects")
    check_output_path(
        matches,
        {"pairs": pairs, "features": features_q, "features_ref": features_r, "objects": objects},
    )
    pair_list = parse_pairs(pairs)
    _check_inputs(pairs, pair_list, features_q, features_r)
    model = build_matcher(conf)
    fingerprint = matches_fingerprint(model.conf, features_q, features_r, objects)
    with StoreWriter(matches, "matches", fingerprint, overwrite) as store:
        todo = find_unique_new_pairs(pair_list, matches, overwrite)
        if not todo:
            logger.info("Skipping matching: all pairs are in %s", matches)
            return matches
        logger.info("Matching %d pairs with %s into %s", len(todo), conf["model"]["name"], matches)
        if opts is not None:
            del model  # each worker builds its own
            _match_parallel(conf, todo, features_q, features_r, store, opts)
        else:
            cache = FeatureCache()
            for a, b in tqdm(todo, desc="match", unit="pair"):
                m0, s0, extra = match_pair(model, cache, features_q, features_r, a, b)
                store.write(*matches_item(a, b, m0, s0, extra))
    logger.info("Finished matching into %s", matches)
    return matches


# pairs per Ray task (see ogul_hloc/benchmarks/scale.py's chunk-size measurement)
DEFAULT_CHUNK_PAIRS = 16


class MatchWorker:
    """A Ray worker's payload: the matcher, built once on ``device`` (unless the conf names
    one), and a feature cache bounded in bytes; a chunk of pairs → their store items."""

    def __init__(
        self, conf: dict, features_q: Path, features_r: Path, cache_bytes: int, device: str
    ):
        conf = copy.deepcopy(conf)
        if conf["model"].get("device") is None:
            conf["model"]["device"] = device
        self.model = build_matcher(conf)
        self.cache = FeatureCache(max_bytes=cache_bytes)
        self.features_q, self.features_r = features_q, features_r

    def __call__(self, pairs: list[tuple[str, str]]) -> dict:
        """Store items of the pairs (pair key, datasets, names), and the cache counters."""
        items = []
        for a, b in pairs:
            m0, s0, extra = match_pair(
                self.model, self.cache, self.features_q, self.features_r, a, b
            )
            items.append(matches_item(a, b, m0, s0, extra))
        stats = {"feature_reads": self.cache.reads, "cache_bytes": self.cache.items.nbytes}
        return {"items": items, "bad": [], "stats": stats}


def schedule_pairs(pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs grouped by their first image (in order of first appearance), so that a worker's
    chunks reuse the images it has cached."""
    first: dict[str, int] = {}
    for a, _ in pairs:
        first.setdefault(a, len(first))
    return sorted(pairs, key=lambda p: first[p[0]])


def _match_parallel(
    conf: dict,
    todo: list[tuple[str, str]],
    features_q: Path,
    features_r: Path,
    store: StoreWriter,
    opts: parallel.RayOptions,
) -> dict:
    """Match the pairs on Ray workers; this process writes each chunk's items."""
    factory = functools.partial(
        MatchWorker, conf, features_q, features_r, int(opts.cache_mb * (1 << 20))
    )
    return parallel.run_chunks(
        factory,
        schedule_pairs(todo),
        opts,
        lambda result: store.write_many(result["items"]),
        desc="match",
        unit="pair",
        default_chunk=DEFAULT_CHUNK_PAIRS,
    )


def match_from_paths(
    conf: dict,
    pairs: Path,
    match_path: Path,
    feature_path_q: Path,
    feature_path_ref: Path,
    overwrite: bool = False,
) -> Path:
    """hloc-compatible variant taking explicit paths."""
    return main(
        conf,
        pairs,
        feature_path_q,
        matches=match_path,
        features_ref=feature_path_ref,
        overwrite=overwrite,
    )


def load_matcher_conf(value: str | Path) -> dict:
    """A matcher conf from a preset name of ``confs`` or a YAML / JSON file holding one."""
    if str(value) in confs:
        return merge_confs(confs[str(value)], {})
    path = Path(value)
    if path.suffix.lower() not in (".yaml", ".yml", ".json") or not path.is_file():
        raise InputError(
            f"Unknown matcher conf '{value}': give a preset ({', '.join(confs)}) or a "
            ".yaml / .json file"
        )
    import yaml

    conf = yaml.safe_load(path.read_text())
    if not isinstance(conf, dict) or not isinstance(conf.get("model"), dict):
        raise InputError(f"{path}: a matcher conf needs 'output' and a 'model' dict with 'name'")
    if "name" not in conf["model"] or "output" not in conf:
        raise InputError(f"{path}: a matcher conf needs 'output' and a 'model' dict with 'name'")
    return conf


def feed_cli_stores(conf: dict, stores: dict[str, Path | None]) -> dict:
    """Set the stores given on the command line (``--objects``, ``--images``) in the model
    conf; one that the matcher's ``store_inputs`` need ("objects") and that is missing is an
    error naming the option."""
    for key, value in stores.items():
        if value is not None:
            conf["model"][key] = str(value)
    inputs = matcher_class(conf).store_inputs
    if "objects" in inputs and conf["model"].get("objects") is None:
        raise InputError(
            f"The matcher '{conf['model']['name']}' reads an object store: give --objects FILE "
            "(ogul detect makes one)"
        )
    return conf


def cli(argv: list[str] | None = None) -> Path:
    """Command line of the matching stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--pairs", type=Path, required=True)
    p.add_argument("--features", type=Path, required=True)
    p.add_argument("--features-ref", type=Path, default=None)
    p.add_argument("--out", type=Path, required=True, help="matches .h5 path")
    p.add_argument(
        "--conf",
        default="NN-mutual",
        help=f"matcher preset ({', '.join(confs)}) or a .yaml / .json matcher conf",
    )
    p.add_argument("--objects", type=Path, default=None, help="object store (object matchers)")
    p.add_argument("--images", type=Path, default=None, help="image root (matchers reading it)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: cuda if any)")
    parallel.add_cli_options(p)
    args = p.parse_args(argv)
    conf = feed_cli_stores(
        load_matcher_conf(args.conf), {"objects": args.objects, "images": args.images}
    )
    if args.device is not None:
        conf["model"]["device"] = args.device
    return main(
        conf,
        args.pairs,
        args.features,
        matches=args.out,
        features_ref=args.features_ref,
        overwrite=args.overwrite,
        **parallel.cli_kwargs(args),
    )
