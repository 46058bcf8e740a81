"""OGuL versus NN matching time per pair at 2k/4k/8k keypoints and 10/50/200 boxes (ratios),
or on the real WxBS pairs with their stores and images (``--pairs wxbs``).

``--boxes 0`` times a pair without boxes, where OGuL falls back to NN with a ratio test. On
WxBS, each OGuL call starts with no image or objects cached (each WxBS image is in one pair),
so that its time includes reading the two images and their objects and making their maps.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..match_features import build_matcher, confs, make_data
from ..ogul.box_kernels import warm_up
from ..ogul.verify_kernels import warm_up as warm_up_verification
from ..synth.facade_pair import make_facade_pair, matcher_data
from ..utils.io import empty_objects
from ..utils.nn_kernels import warm_up as warm_up_top2
from ..utils.threads import set_threads
from ..utils.weights import add_weights_option
from . import wxbs

if TYPE_CHECKING:
    from ..utils.base_model import BaseModel

# OGuL's stages in the order they run (``match_ogul``'s timings), as the breakdown prints them
STAGES = (
    "image reading",
    "image maps",
    "similarity",
    "top-k",
    "boxes",
    "verification",
    "refinement",
    "guided",
    "nn",
    "other",
)
# per feature: the NN method and the OGuL method compared on WxBS (``ogul benchmark wxbs``'s)
WXBS_METHODS = {
    "sift": ("sift+nn-ratio", "sift+ogul"),
    "aliked": ("aliked+nn-mutual", "aliked+ogul"),
}
DEFAULT_WXBS_ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "wxbs"


def synthetic_pair(num_kp: int, num_boxes: int, seed: int = 0) -> dict:
    """A facade pair (synth.facade_pair) with num_kp keypoints (3/4 on the facade) and num_boxes
    boxes per image (a window grid plus distractors), as a matcher data dict; with 0 boxes the
    same keypoints and no detection in either image."""
    if num_boxes == 0:
        data = synthetic_pair(num_kp, 10, seed)
        for i in (0, 1):
            data[f"objects{i}"] = empty_objects(len(data[f"objects{i}"]["box_descriptors"]))
        return data
    cols = max(1, int(np.sqrt(num_boxes * 4 / 3)))
    rows = max(1, num_boxes // cols)
    n_points = (3 * num_kp) // 4
    pair = make_facade_pair(
        seed,
        grid=(rows, cols),
        n_distractors=num_boxes - rows * cols,
        n_points=n_points,
        n_clutter=num_kp - n_points,
    )
    return matcher_data(pair)


def _cold(model: BaseModel) -> None:
    """Forget the images and objects a matcher has cached (its next call reads them again)."""
    for name in ("evidence_cache", "object_cache"):
        cache = getattr(model, name, None)
        if cache is not None:
            cache.clear()


def _time_pair(
    models: list, data: dict, repeats: int, cold: bool = False
) -> tuple[list[float], list[dict]]:
    """Fastest of ``repeats`` runs per model, the models alternating (after one warm-up run
    each), so that load from other processes hits all of them alike; and the ``timings`` the
    fastest run of each model returned (OGuL's stages, empty for NN). ``cold``: each run
    starts with no image or objects cached in the matcher."""
    best = [float("inf")] * len(models)
    stages: list[dict] = [{} for _ in models]
    for m in models:
        m(data)
    for _ in range(repeats):
        for k, m in enumerate(models):
            if cold:
                _cold(m)
            t = time.perf_counter()
            out = m(data)
            dt = time.perf_counter() - t
            if dt < best[k]:
                best[k], stages[k] = dt, dict(out.get("timings", {}))
    return best, stages


def run(
    kps: tuple[int, ...] = (2048, 4096, 8192),
    boxes: tuple[int, ...] = (10, 50, 200),
    repeats: int = 5,
    threads: int = 1,
) -> list[dict]:
    """Rows of {keypoints, boxes, nn_s, ogul_s, ratio, stages} measured in one run (stages:
    OGuL's seconds per stage in its fastest run)."""
    set_threads(threads)
    nn = build_matcher(confs["NN-ratio"])
    ogul = build_matcher(confs["ogul"])
    rows = []
    for n in kps:
        for m in boxes:
            data = synthetic_pair(n, m)
            (t_nn, t_ogul), (_, stages) = _time_pair([nn, ogul], data, repeats)
            rows.append(
                {
                    "keypoints": n,
                    "boxes": m,
                    "nn_s": t_nn,
                    "ogul_s": t_ogul,
                    "ratio": t_ogul / t_nn,
                    "stages": stages,
                }
            )
    return rows


def wxbs_run(
    root: str | Path,
    work: str | Path,
    weights_dir: str | Path | None = None,
    features: tuple[str, ...] = ("sift", "aliked"),
    repeats: int = 3,
    limit: int | None = None,
    threads: int = 1,
    warm: bool = False,
) -> list[dict]:
    """Rows of {features, pairs, nn_s, ogul_s, ratio, stages} on the WxBS pairs under root
    (the first ``limit``), their stores built or reused under ``work`` (``wxbs.prepare_method``):
    seconds per pair (the sum over pairs of each pair's fastest run, over the pairs), OGuL's
    images included (``warm``: cached, as in a pipeline where each image is in many pairs);
    stages: OGuL's seconds per pair and stage (fastest runs)."""
    set_threads(threads)
    root, work = Path(root), Path(work)
    if not root.is_dir():
        raise FileNotFoundError(f"WxBS root {root} is not a folder (give --root DIR)")
    pairs = wxbs.find_pairs(root)[:limit]
    if not pairs:
        raise ValueError(f"WxBS root {root}: no CATEGORY/SCENE/corrs.txt pair found")
    images = sorted({n for _, a, b, _ in pairs for n in (a, b)})
    work.mkdir(parents=True, exist_ok=True)
    wd = Path(weights_dir) if weights_dir else None
    rows = []
    for feat in features:
        methods = WXBS_METHODS[feat]
        prepared = [wxbs.prepare_method(m, root, work, images, wd) for m in methods]
        models = [p[3] for p in prepared]
        cache, path = prepared[0][4], prepared[0][1]
        t_nn = t_ogul = 0.0
        stages: dict[str, float] = {}
        for _, a, b, _ in pairs:
            data = make_data(cache.get(path, a), cache.get(path, b), a, b)
            (dn, do), (_, st) = _time_pair(models, data, repeats, cold=not warm)
            t_nn, t_ogul = t_nn + dn, t_ogul + do
            for k, v in st.items():
                stages[k] = stages.get(k, 0.0) + v / len(pairs)
        rows.append(
            {
                "features": feat,
                "methods": methods,
                "pairs": len(pairs),
                "nn_s": t_nn / len(pairs),
                "ogul_s": t_ogul / len(pairs),
                "ratio": t_ogul / t_nn,
                "stages": stages,
            }
        )
    return rows


def _stage_names(rows: list[dict]) -> list[str]:
    """The stages of the rows, in running order (unknown ones last)."""
    found = {k for r in rows for k in r["stages"]}
    return [n for n in STAGES if n in found] + sorted(found - set(STAGES))


def format_wxbs(rows: list[dict], warm: bool = False) -> str:
    """The WxBS table: NN and OGuL seconds per pair, their ratio and OGuL's ms per stage."""
    names = _stage_names(rows)
    head = f"{'features':>8} {'pairs':>5} {'NN (s)':>8} {'OGuL (s)':>9} {'OGuL/NN':>8}"
    lines = [head + "".join(f" {n:>13}" for n in names)]
    for r in rows:
        line = (
            f"{r['features']:>8} {r['pairs']:>5} {r['nn_s']:8.3f} {r['ogul_s']:9.3f} "
            f"{r['ratio']:8.2f}"
        )
        lines.append(line + "".join(f" {1e3 * r['stages'].get(n, 0.0):13.1f}" for n in names))
    images = (
        "its images and objects cached (--warm)"
        if warm
        else "reading its images and objects each run"
    )
    lines.append(
        f"(seconds per pair, each pair's fastest run, OGuL {images}; "
        "stage columns: OGuL's ms per pair)"
    )
    return "\n".join(lines)


def _first_call_line() -> str:
    """The compiled box stage's, verification's and the top-2's first calls in this process,
    which no per-pair time includes."""
    return (
        f"box stage kernels: first call {warm_up():.2f} s, verification kernels "
        f"{warm_up_verification():.2f} s, top-2 (NN and OGuL) {warm_up_top2():.2f} s (numba "
        "compile, or load from its cache), made when the matcher is built; not in the times above"
    )


def cli(argv: list[str] | None = None) -> list[dict]:
    """Print the OGuL/NN time table (synthetic pairs, or ``--pairs wxbs``)."""
    p = argparse.ArgumentParser(prog="ogul benchmark speed", description=__doc__)
    p.add_argument("--keypoints", default="2048,4096,8192")
    p.add_argument("--boxes", default="10,50,200")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--breakdown", action="store_true", help="also OGuL's time per stage (ms, fastest run)"
    )
    p.add_argument(
        "--pairs",
        choices=("synthetic", "wxbs"),
        default="synthetic",
        help="synthetic facade pairs (default), or the real WxBS pairs with their images",
    )
    p.add_argument("--root", type=Path, default=DEFAULT_WXBS_ROOT, help="WxBS root folder")
    p.add_argument(
        "--work-dir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ogul-speed-wxbs",
        help="WxBS feature/object stores (built there when absent; reused)",
    )
    p.add_argument("--features", default="sift,aliked", help="WxBS: comma-separated features")
    p.add_argument("--limit", type=int, default=None, help="WxBS: the first N pairs only")
    p.add_argument(
        "--warm",
        action="store_true",
        help="WxBS: OGuL's images and objects stay cached between runs (a pipeline, each image "
        "in many pairs)",
    )
    add_weights_option(p)
    a = p.parse_args(argv)
    if a.pairs == "wxbs":
        feats = tuple(f for f in a.features.split(",") if f)
        unknown = sorted(set(feats) - set(WXBS_METHODS))
        if unknown:
            p.error(f"unknown features {unknown}; choose from {sorted(WXBS_METHODS)}")
        rows = wxbs_run(
            a.root, a.work_dir, a.weights_dir, feats, a.repeats, a.limit, a.threads, a.warm
        )
        print(format_wxbs(rows, a.warm))
        print(_first_call_line())
        return rows
    rows = run(
        tuple(int(x) for x in a.keypoints.split(",")),
        tuple(int(x) for x in a.boxes.split(",")),
        a.repeats,
        a.threads,
    )
    names = _stage_names(rows) if a.breakdown else []
    head = f"{'keypoints':>9} {'boxes':>6} {'NN (s)':>8} {'OGuL (s)':>9} {'OGuL/NN':>8}"
    print(head + "".join(f" {n:>12}" for n in names))
    for r in rows:
        line = (
            f"{r['keypoints']:>9} {r['boxes']:>6} {r['nn_s']:8.3f} {r['ogul_s']:9.3f} "
            f"{r['ratio']:8.2f}"
        )
        print(line + "".join(f" {1e3 * r['stages'].get(n, 0.0):12.1f}" for n in names))
    if names:
        print("(stage columns: OGuL's ms per stage in its fastest run; NN runs similarity + top-2)")
    print(_first_call_line())
    return rows
