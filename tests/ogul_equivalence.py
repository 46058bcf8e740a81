"""OGuL's matches and diagnostics on fixed inputs, to compare two checkouts point for point.

Run it with PYTHONPATH set to a checkout (it uses only the hloc adapter, ``build_matcher``,
the presets and the synthetic facade pair, which every checkout since issue 24 has):

    python tests/ogul_equivalence.py synthetic OUT.npz [--full] [--images DIR]
    python tests/ogul_equivalence.py wxbs OUT.npz --work WXBS_WORK --root WXBS_ROOT
    python tests/ogul_equivalence.py compare A.npz B.npz

``synthetic``: facade pairs (some with images drawn from their boxes, one with no box in image
1) under OGuL's presets and ablations; ``wxbs``: the WxBS pairs of WXBS_WORK/pairs.txt with
its cached features and objects, for sift+ogul and aliked+ogul. Each array is saved as
``CASE/KEY`` (matches0, matching_scores0 and every diagnostics array); ``compare`` prints the
cases whose arrays differ and exits 1 when any does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# conf overrides of the preset "ogul" (flat keys, as presets and users' YAML spell them)
ABLATIONS = {
    "default": {},
    "aliked": {"keep_mutual_nn": True, "unverified": "drop", "fallback_ratio_threshold": None},
    "mveto": {"nn_check_ratio": None, "nn_check_min_matches": 30},
    "vp": {"vp_constraint": True},
    "noadd": {"additional_matches": False},
    "nocheck": {"nn_check": False},
    "refine-guided": {"refine_guided": True},
    "mutualfb": {"fallback_ratio_threshold": None},
    "paper": {"nn_check": False, "keep_confident_nn": False},
    "s1": {"nn_below_evidence": True, "fallback_ratio_threshold": 0.8},
    "s2": {
        "unverified": "drop",
        "fallback_ratio_threshold": 0.8,
        "nn": {"ratio_threshold": 0.8, "distance_threshold": None, "do_mutual_check": True},
    },
    "s5": {"evidence_level": 2.0},
    "rank": {"rank_by_evidence": True},
    "noverify": {"verify": False},
    "guided-mutual": {"guided_mutual": True, "guided_ratio_threshold": 0.9},
}
QUICK = ("default", "aliked", "paper", "s5", "rank")
# defaults changed since the frozen checkout, pinned to their value there in every case that
# does not set them, so that both checkouts run the same conf (guided_mutual: on since
# 2026-12-25; the "guided-mutual" case runs it)
PINNED = {"guided_mutual": False}


def draw_images(pair: dict, root: Path, names: tuple[str, str]) -> None:
    """Grey images of a facade pair: its boxes filled on a textured wall (for the evidence)."""
    import cv2

    w, h = pair["image_size"]
    rng = np.random.default_rng(0)
    for i, name in enumerate(names):
        img = cv2.GaussianBlur(rng.uniform(90, 170, (h, w)).astype(np.float32), (0, 0), 2)
        for k, q in enumerate(np.asarray(pair[f"objects{i}"]["boxes"]).reshape(-1, 4, 2)):
            cv2.fillPoly(img, [np.round(q).astype(np.int32)], 30.0 + 8 * (k % 5))
        cv2.imwrite(str(root / name), np.clip(img, 0, 255).astype(np.uint8))


def _record(out: dict, case: str, pred: dict) -> None:
    out[f"{case}/matches0"] = pred["matches0"][0].cpu().numpy()
    out[f"{case}/matching_scores0"] = pred["matching_scores0"][0].cpu().numpy()
    for k, v in (pred.get("diagnostics") or {}).items():
        out[f"{case}/diag/{k}"] = np.asarray(v)


def synthetic(full: bool, images: Path) -> dict:
    """Arrays of every synthetic case."""
    from ogul_hloc.match_features import build_matcher
    from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

    images.mkdir(parents=True, exist_ok=True)
    seeds = (0, 1, 2) if full else (0,)
    pairs = {}
    for s in seeds:
        n = (1500, 800) if full else (500, 300)
        p = make_facade_pair(s, grid=(3, 4), n_points=n[0], n_clutter=n[1])
        names = (f"p{s}a.png", f"p{s}b.png")
        draw_images(p, images, names)
        pairs[f"seed{s}"] = (p, names)
    # a night-like pair with distractor boxes, and one whose image-1 boxes are moved by 60 px
    # (a wrong box homography: unverified or vetoed candidates)
    night = make_facade_pair(5, grid=(4, 6), n_distractors=10, n_points=600, desc_noise1=6.0)
    shifted = make_facade_pair(6, grid=(3, 4), n_points=500, n_clutter=300, desc_noise1=1.0)
    for pid, p in (("night", night), ("shifted", shifted)):
        names = (f"{pid}a.png", f"{pid}b.png")
        draw_images(p, images, names)
        pairs[pid] = (p, names)
    shifted["objects1"] = {**shifted["objects1"], "boxes": shifted["objects1"]["boxes"] + 60.0}
    out: dict = {}
    for ab in ABLATIONS if full else QUICK:
        for with_images in (True, False) if full else (ab != "aliked",):
            conf = {"name": "ogul", **PINNED, **ABLATIONS[ab]}
            if with_images:
                conf["images"] = str(images)
            model = build_matcher({"model": conf})
            for pid, (p, names) in pairs.items():
                data = matcher_data(p, names=names)
                _record(out, f"{pid}/{ab}/{'img' if with_images else 'noimg'}", model(data))
            if ab == "default":  # no box in image 1: the fallback NN
                p, names = pairs["seed0"]
                data = matcher_data(p, names=names)
                data["objects1"] = {**p["objects1"], "boxes": np.zeros((0, 4, 2), np.float32)}
                dim = np.asarray(p["objects1"]["box_descriptors"]).shape[0]
                data["objects1"]["box_descriptors"] = np.zeros((dim, 0), np.float32)
                _record(out, f"noboxes/{ab}/{'img' if with_images else 'noimg'}", model(data))
    return out


def wxbs(work: Path, root: Path) -> dict:
    """Arrays of sift+ogul and aliked+ogul on the WxBS pairs with cached stores."""
    from ogul_hloc import match_features
    from ogul_hloc.benchmarks.wxbs import method_stage_confs

    pairs = [line.split() for line in (work / "pairs.txt").read_text().splitlines() if line]
    out: dict = {}
    for method in ("sift+ogul", "aliked+ogul"):
        confs = method_stage_confs(method, None)
        feats = work / f"{confs['features']['output']}.h5"
        mconf = confs["matcher"]
        mconf["model"]["objects"] = str(work / f"{confs['objects']['output']}.h5")
        mconf["model"]["images"] = str(root)
        model = match_features.build_matcher(mconf)
        cache = match_features.FeatureCache()
        for a, b in pairs:
            data = match_features.make_data(cache.get(feats, a), cache.get(feats, b), a, b)
            _record(out, f"{method}/{Path(a).parent.as_posix()}", model(data))
    return out


def compare(a: dict, b: dict) -> list[str]:
    """Cases (the key before the last '/') whose arrays differ, or that only one side has."""
    bad = set()
    for k in set(a) | set(b):
        case = k.split("/diag/")[0] if "/diag/" in k else k.rsplit("/", 1)[0]
        if k not in a or k not in b:
            bad.add(f"{case} ({k} on one side only)")
        elif a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=True):
            bad.add(f"{case} ({k.rsplit('/', 1)[-1]})")
    return sorted(bad)


def unscore_vetoed(arrays: dict) -> dict:
    """``arrays`` with each vetoed candidate's ``homography_score`` NaN: since the veto runs
    before verification, a vetoed candidate is not scored (a checkout before that scored it)."""
    out = dict(arrays)
    for k, v in arrays.items():
        if k.endswith("homography_score"):
            status = arrays.get(k[: -len("homography_score")] + "candidate_status")
            if status is not None and status.shape == v.shape:
                out[k] = np.where(status == 2, np.nan, v)
    return out


def cases(arrays: dict) -> set[str]:
    """The case names of a result."""
    return {k.rsplit("/", 1)[0] for k in arrays if k.endswith("/matches0")}


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synthetic")
    s.add_argument("out", type=Path)
    s.add_argument("--full", action="store_true")
    s.add_argument("--images", type=Path, default=None)
    w = sub.add_parser("wxbs")
    w.add_argument("out", type=Path)
    w.add_argument("--work", type=Path, required=True)
    w.add_argument("--root", type=Path, required=True)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "compare":
        a, b = dict(np.load(args.a)), dict(np.load(args.b))
        bad = compare(a, b)
        n = len(cases(a) | cases(b))
        print(f"identical on {n - len({x.split(' ')[0] for x in bad})}/{n} cases")
        for line in bad:
            print("differs:", line)
        return 1 if bad else 0
    if args.cmd == "synthetic":
        arrays = synthetic(args.full, args.images or args.out.with_suffix(".images"))
    else:
        arrays = wxbs(args.work, args.root)
    np.savez(args.out, **arrays)
    print(f"{len(cases(arrays))} cases -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
