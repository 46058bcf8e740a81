"""Scene grouping and the seeded train/val/test split by scene of LabelMeFacade and SPB facades.

LabelMeFacade: a scene is the name prefix before ``__`` plus a run of consecutive photo numbers
(same letters before the number, gap <= 3); names without a trailing number are their own scene.
The LabelMeFacade test scenes are drawn first among scenes whose images all lie in the ``val``
list of ``labelmefacade_split.json`` (the split the shipped windownet was trained against): with
the committed data that is all 37 such scenes (38 images, 2 of them night), topped up to 15 % of
the 500 scenes with scenes drawn at random from the rest (which the old windownet may have seen).
Night scenes (``barcelona_spain_night``) are split on their own so that val and test both hold
real night images.

SPB: consecutive ``img_N`` are grouped into one scene only when ORB features with a ratio test
and a RANSAC homography link them with >= 40 inliers; otherwise each image is its own scene.

Run ``python -m ogul_hloc.detection.scenes --lmf DIR --spb DIR`` to rewrite
``splits/scene_split.json`` (and ``splits/labelmefacade_unseen.json``, see ``unseen_split``).
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from .. import logger

SCENE_SPLIT_PATH = Path(__file__).resolve().parent / "splits" / "scene_split.json"
OLD_LMF_SPLIT_PATH = Path(__file__).resolve().parent / "splits" / "labelmefacade_split.json"
UNSEEN_SPLIT_PATH = Path(__file__).resolve().parent / "splits" / "labelmefacade_unseen.json"
IMAGE_EXTS = (".jpg", ".jpeg", ".png")
FRACTIONS = (0.75, 0.10, 0.15)
NIGHT_TAG = "barcelona_spain_night"
MIN_LINK_INLIERS = 40
MAX_GAP = 3


def image_stems(image_dir: Path) -> list[str]:
    """Sorted stems of the image files in a folder."""
    return sorted(p.stem for p in Path(image_dir).iterdir() if p.suffix.lower() in IMAGE_EXTS)


def lmf_scenes(stems: list[str], max_gap: int = MAX_GAP) -> list[list[str]]:
    """LabelMeFacade scenes: prefix before ``__`` plus runs of photo numbers with gap <= max_gap."""
    groups: dict[tuple[str, str], list[tuple[int, str]]] = defaultdict(list)
    scenes: list[list[str]] = []
    for s in sorted(stems):
        prefix, _, suffix = s.partition("__")
        m = re.match(r"^(.*?)(\d+)$", suffix)
        if m is None:
            scenes.append([s])
            continue
        groups[(prefix, m.group(1))].append((int(m.group(2)), s))
    for key in sorted(groups):
        items = sorted(groups[key])
        run, last = [items[0][1]], items[0][0]
        for num, s in items[1:]:
            if num - last <= max_gap:
                run.append(s)
            else:
                scenes.append(run)
                run = [s]
            last = num
        scenes.append(run)
    return sorted(sorted(sc) for sc in scenes)


def _orb_features(path: Path, max_side: int = 640) -> tuple[list, np.ndarray | None]:
    """ORB keypoints and descriptors of an image resized to max_side."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"cannot decode image file (corrupt or unsupported): {path}")
    s = min(1.0, max_side / max(img.shape[:2]))
    if s < 1.0:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    orb = cv2.ORB_create(nfeatures=2000)
    return orb.detectAndCompute(img, None)


def homography_inliers(f1: tuple, f2: tuple, ratio: float = 0.8) -> int:
    """RANSAC homography inliers (5 px) of ratio-tested ORB matches between two images."""
    (k1, d1), (k2, d2) = f1, f2
    if d1 is None or d2 is None or len(k1) < 8 or len(k2) < 8:
        return 0
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d1, d2, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 8:
        return 0
    p1 = np.float32([k1[m.queryIdx].pt for m in good])
    p2 = np.float32([k2[m.trainIdx].pt for m in good])
    _, mask = cv2.findHomography(p1, p2, cv2.RANSAC, 5.0, maxIters=2000, confidence=0.999)
    return 0 if mask is None else int(mask.sum())


def spb_scenes(
    image_dir: Path, stems: list[str], min_inliers: int = MIN_LINK_INLIERS
) -> tuple[list[list[str]], list[tuple[str, str, int]]]:
    """SPB scenes: consecutive img_N linked by >= min_inliers homography inliers; and the links."""
    from tqdm import tqdm

    def num(s: str) -> int:
        m = re.search(r"(\d+)$", s)
        return int(m.group(1)) if m else -1

    order = sorted(stems, key=lambda s: (num(s), s))
    exts = {p.stem: p for p in Path(image_dir).iterdir() if p.suffix.lower() in IMAGE_EXTS}
    scenes: list[list[str]] = [[order[0]]] if order else []
    links = []
    prev = _orb_features(exts[order[0]]) if order else None
    for a, b in tqdm(list(zip(order[:-1], order[1:])), desc="linking SPB scenes", leave=False):
        cur = _orb_features(exts[b])
        n = homography_inliers(prev, cur) if num(b) == num(a) + 1 else 0
        if n >= min_inliers:
            scenes[-1].append(b)
            links.append((a, b, n))
        else:
            scenes.append([b])
        prev = cur
    return sorted(sorted(sc) for sc in scenes), links


def _draw(scenes: list[list[str]], n: int, rng: np.random.Generator) -> list[int]:
    """Indices of n scenes drawn without replacement."""
    n = min(n, len(scenes))
    return sorted(rng.choice(len(scenes), size=n, replace=False).tolist()) if n else []


def split_scenes(
    scenes: list[list[str]],
    seed: int = 0,
    test_pool: set[str] | None = None,
    fractions: tuple[float, float, float] = FRACTIONS,
) -> dict[str, list[str]]:
    """Seeded train/val/test split of whole scenes; test drawn first from scenes in test_pool."""
    rng = np.random.default_rng(seed)
    n = len(scenes)
    n_val, n_test = round(fractions[1] * n), round(fractions[2] * n)
    rest = list(range(n))
    test: list[int] = []
    if test_pool is not None:
        pool = [i for i in rest if all(s in test_pool for s in scenes[i])]
        test = [pool[j] for j in _draw([scenes[i] for i in pool], n_test, rng)]
        rest = [i for i in rest if i not in set(test)]
    more = [rest[j] for j in _draw([scenes[i] for i in rest], n_test - len(test), rng)]
    test += more
    rest = [i for i in rest if i not in set(more)]
    val = [rest[j] for j in _draw([scenes[i] for i in rest], n_val, rng)]
    train = [i for i in rest if i not in set(val)]
    out = {}
    for name, idx in (("train", train), ("val", val), ("test", test)):
        out[name] = sorted(s for i in idx for s in scenes[i])
    return out


def split_lmf(stems: list[str], seed: int = 0, old_split: Path = OLD_LMF_SPLIT_PATH) -> dict:
    """LabelMeFacade split by scene; night scenes split on their own (one kept for val)."""
    old_val = {Path(n).stem for n in json.loads(Path(old_split).read_text())["val"]}
    scenes = lmf_scenes(stems)
    night = [sc for sc in scenes if any(NIGHT_TAG in s for s in sc)]
    day = [sc for sc in scenes if not any(NIGHT_TAG in s for s in sc)]
    out = split_scenes(day, seed=seed, test_pool=old_val)
    # night: test = scenes all in old val (at most half), val = one of the rest, train = others
    rng = np.random.default_rng(seed + 1)
    pool = [sc for sc in night if all(s in old_val for s in sc)][: max(1, len(night) // 2)]
    others = [sc for sc in night if sc not in pool]
    iv = _draw(others, 1, rng)
    parts = {
        "test": pool,
        "val": [others[i] for i in iv],
        "train": [sc for i, sc in enumerate(others) if i not in iv],
    }
    for k, scs in parts.items():
        out[k] = sorted(out[k] + [s for sc in scs for s in sc])
    return out


def build_scene_split(
    lmf_root: Path, spb_root: Path, out: Path = SCENE_SPLIT_PATH, seed: int = 0
) -> dict:
    """Group both datasets into scenes, split them and write the JSON split file."""
    lmf_stems = image_stems(Path(lmf_root) / "images")
    spb_stems = image_stems(Path(spb_root) / "images")
    spb_sc, links = spb_scenes(Path(spb_root) / "images", spb_stems)
    logger.info("SPB: %d scenes from %d images, %d links", len(spb_sc), len(spb_stems), len(links))
    split = {
        "description": (
            "Split by scene (ogul_hloc.detection.scenes.build_scene_split, seed "
            f"{seed}, ~75/10/15 % of scenes). LabelMeFacade: prefix before '__' plus "
            f"runs of photo numbers with gap <= {MAX_GAP}; test drawn first among scenes "
            "wholly in labelmefacade_split.json val. SPB: consecutive img_N grouped when "
            f"ORB + RANSAC homography gives >= {MIN_LINK_INLIERS} inliers."
        ),
        "seed": seed,
        "spb_links": [list(x) for x in links],
        "labelmefacade": split_lmf(lmf_stems, seed=seed),
        "spb": split_scenes(spb_sc, seed=seed),
    }
    Path(out).write_text(json.dumps(split, indent=1) + "\n")
    return split


def load_scene_split(path: Path = SCENE_SPLIT_PATH) -> dict[str, dict[str, list[str]]]:
    """The committed scene split: {dataset: {train|val|test: [image stems]}}."""
    d = json.loads(Path(path).read_text())
    return {k: d[k] for k in ("labelmefacade", "spb")}


def unseen_split(
    split: dict[str, dict[str, list[str]]], old_split: Path = OLD_LMF_SPLIT_PATH, seed: int = 0
) -> dict[str, list[str]]:
    """LabelMeFacade images that neither the shipped windownet (trained on ``old_split``'s
    train) nor a scene-split run (trained on ``split``'s train) saw: the test scenes wholly
    outside the old train, halved by scene (seeded; night scenes halved on their own) into
    ``val`` (for choosing among models) and ``test`` (kept for the final look)."""
    old_train = {Path(n).stem for n in json.loads(Path(old_split).read_text())["train"]}
    test = split["labelmefacade"]["test"]
    scenes = [sc for sc in lmf_scenes(test) if not any(s in old_train for s in sc)]
    rng = np.random.default_rng(seed)
    out: dict[str, list[str]] = {"val": [], "test": []}
    for night in (False, True):
        group = [sc for sc in scenes if any(NIGHT_TAG in s for s in sc) == night]
        iv = set(_draw(group, len(group) // 2 + len(group) % 2 * int(night), rng))
        for i, sc in enumerate(group):
            out["val" if i in iv else "test"] += sc
    return {k: sorted(v) for k, v in out.items()}


def write_unseen_split(split_path: Path = SCENE_SPLIT_PATH, out: Path = UNSEEN_SPLIT_PATH) -> dict:
    """Write ``unseen_split`` of the committed scene split as {"labelmefacade": {val, test}}."""
    parts = unseen_split(load_scene_split(split_path))
    d = {
        "description": (
            "LabelMeFacade images neither the shipped windownet.pt (labelmefacade_split.json "
            "train) nor scene-split runs (scene_split.json train) trained on: the scene-split "
            "test scenes outside the old train, halved by scene (scenes.unseen_split, seed 0). "
            "val: for choosing among models; test: with scene_split test, the final look only."
        ),
        "labelmefacade": parts,
    }
    Path(out).write_text(json.dumps(d, indent=1) + "\n")
    return d


def main(argv: list[str] | None = None) -> None:
    """Command line: rewrite the scene split from the two dataset folders."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lmf", type=Path, required=True, help="LabelMeFacade root (images/)")
    ap.add_argument("--spb", type=Path, required=True, help="SPB facades root (images/)")
    ap.add_argument("--out", type=Path, default=SCENE_SPLIT_PATH)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    s = build_scene_split(a.lmf, a.spb, a.out, a.seed)
    write_unseen_split(a.out, Path(a.out).with_name(UNSEEN_SPLIT_PATH.name))
    for ds in ("labelmefacade", "spb"):
        print(ds, {k: len(v) for k, v in s[ds].items()})


if __name__ == "__main__":
    main()
