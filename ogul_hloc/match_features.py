"""Match the local features of a list of image pairs into an hloc-layout matches.h5."""

from __future__ import annotations

import argparse
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .utils.base_model import dynamic_load, merge_confs
from .utils.io import (
    StoreError,
    names_in_store,
    names_to_pair,
    names_to_pair_old,
    open_h5,
    read_features,
    write_matches,
)
from .utils.parsers import parse_pairs

confs = {
    "NN-mutual": {
        "output": "matches-NN-mutual",
        "model": {"name": "nearest_neighbor", "do_mutual_check": True},
    },
    "NN-ratio": {
        "output": "matches-NN-mutual-ratio.8",
        "model": {"name": "nearest_neighbor", "do_mutual_check": True, "ratio_threshold": 0.8},
    },
    "NN-superpoint": {
        "output": "matches-NN-mutual-dist.7",
        "model": {"name": "nearest_neighbor", "do_mutual_check": True, "distance_threshold": 0.7},
    },
    "adalam": {"output": "matches-adalam", "model": {"name": "adalam"}},
    "ogul": {"output": "matches-ogul", "model": {"name": "ogul"}},
    # learned descriptors (ALIKED): mutual NN matches are kept, guided matches of verified
    # homographies fill in (an unverified one adds nothing)
    "ogul-aliked": {
        "output": "matches-ogul-aliked",
        "model": {"name": "ogul", "keep_mutual_nn": True, "unverified": "drop"},
    },
}


class FeatureCache:
    """A small LRU cache of per-image feature dicts read from features files."""

    def __init__(self, size: int = 64):
        self.size = size
        self.items: OrderedDict[tuple[str, str], dict] = OrderedDict()

    def get(self, path: Path, name: str) -> dict:
        """Features of one image (cached)."""
        key = (str(path), name)
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        feats = read_features(path, name)
        self.items[key] = feats
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return feats


def build_matcher(conf: dict):
    """Instantiate the matcher of a conf (selected by conf['model']['name'])."""
    model_conf = dict(conf["model"])
    name = model_conf.pop("name")
    return dynamic_load("ogul_hloc.matchers", name)(model_conf)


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


CONF_ATTR = "matcher_conf"
# where a store lives does not change the matches
_CONF_IGNORED = ("objects",)


def conf_fingerprint(model_conf: dict) -> str:
    """JSON of a matcher's resolved conf (defaults included), as stored in the matches file."""
    c = {k: v for k, v in dict(model_conf).items() if k not in _CONF_IGNORED}
    if c.get("images") is not None:  # whether images are used changes the matches, not where
        c["images"] = True
    return json.dumps(c, sort_keys=True, default=str)


def check_matcher_conf(path: Path, fingerprint: str, overwrite: bool) -> bool:
    """Refuse to resume a matches file written with another matcher conf; True if it has none."""
    if overwrite or not path.exists():
        return True
    with open_h5(path) as f:
        old = f.attrs.get(CONF_ATTR)
    if old is None:
        return False  # an older file: resumed as before, left unlabelled
    if old != fingerprint:
        a, b = json.loads(old), json.loads(fingerprint)
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise StoreError(
            f"{path} holds matches of another matcher conf (differs in {', '.join(diff)}); "
            "pass overwrite=True (--overwrite) or write to a new file"
        )
    return True


def find_unique_new_pairs(pairs: list[tuple[str, str]], match_path: Path | None, overwrite: bool):
    """Drop duplicate pairs (either order) and pairs already in the matches file."""
    seen: set[tuple[str, str]] = set()
    unique = []
    for a, b in pairs:
        if (a, b) in seen or (b, a) in seen:
            continue
        seen.add((a, b))
        unique.append((a, b))
    if overwrite or match_path is None or not match_path.exists():
        return unique
    out = []
    with open_h5(match_path) as f:
        for a, b in unique:
            keys = (
                names_to_pair(a, b),
                names_to_pair(b, a),
                names_to_pair_old(a, b),
                names_to_pair_old(b, a),
            )
            if any(k in f and "matches0" in f[k] for k in keys):
                continue
            out.append((a, b))
    return out


def main(
    conf: dict,
    pairs: str | Path,
    features: str | Path,
    export_dir: str | Path | None = None,
    matches: str | Path | None = None,
    features_ref: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Match every pair of a pairs file and write matches0/matching_scores0 per pair."""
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
    pair_list = parse_pairs(pairs)
    names_q = names_in_store(features_q)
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
    model = build_matcher(conf)
    fingerprint = conf_fingerprint(model.conf)
    label = check_matcher_conf(matches, fingerprint, overwrite)
    todo = find_unique_new_pairs(pair_list, matches, overwrite)
    if not todo:
        logger.info("Skipping matching: all pairs are in %s", matches)
        return matches
    logger.info("Matching %d pairs with %s into %s", len(todo), conf["model"]["name"], matches)
    if label:
        matches.parent.mkdir(parents=True, exist_ok=True)
        with open_h5(matches, "a") as f:
            f.attrs[CONF_ATTR] = fingerprint
    cache = FeatureCache()
    for a, b in tqdm(todo, desc="match", unit="pair"):
        data = make_data(cache.get(features_q, a), cache.get(features_r, b), a, b)
        try:
            pred = model(data)
        except Exception as e:
            raise RuntimeError(f"Matching failed on pair ({a}, {b}): {e}") from e
        m0 = pred["matches0"][0].cpu().numpy().astype(np.int32)
        s0 = pred["matching_scores0"][0].cpu().numpy().astype(np.float32)
        extra = {}
        for k, v in (pred.get("diagnostics") or {}).items():
            extra[f"ogul_{k}" if not k.startswith("ogul_") else k] = np.asarray(v)
        write_matches(matches, a, b, m0, s0, extra=extra)
    logger.info("Finished matching into %s", matches)
    return matches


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


def cli(argv: list[str] | None = None) -> Path:
    """Command line of the matching stage."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--pairs", type=Path, required=True)
    p.add_argument("--features", type=Path, required=True)
    p.add_argument("--features-ref", type=Path, default=None)
    p.add_argument("--out", type=Path, required=True, help="matches .h5 path")
    p.add_argument("--conf", default="NN-mutual", choices=list(confs))
    p.add_argument("--objects", type=Path, default=None, help="object store (ogul)")
    p.add_argument("--images", type=Path, default=None, help="image root: evidence (ogul)")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    conf = merge_confs(confs[args.conf], {})
    if args.objects is not None:
        conf["model"]["objects"] = str(args.objects)
    if args.images is not None:
        conf["model"]["images"] = str(args.images)
    return main(
        conf,
        args.pairs,
        args.features,
        matches=args.out,
        features_ref=args.features_ref,
        overwrite=args.overwrite,
    )
