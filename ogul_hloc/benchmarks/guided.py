"""`ogul benchmark guided`: quick measurements of homography-guided matching (not tests).

    ogul benchmark guided synth                     # guided vs NN, refinement on/off (synthetic)
    ogul benchmark guided wglbs --root DIR/WGLBS    # the same on the real WGLBS night pairs

``synth`` runs on synthetic facade pairs with known homography; ``wglbs`` simulates a two-box
homography from the hand-marked correspondences of each night pair of a WxBS WGLBS folder.
(OGuL versus NN run time: ``ogul benchmark speed``.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from ..matchers.nearest_neighbor import NearestNeighbor
from ..matchers.ogul import OGuL
from ..ogul.guided import convex_hull, guided_matching, similarity_matrix
from ..ogul.homography import corner_error, fit_homography, project
from ..synth.facade_pair import make_facade_pair, matcher_data, recall_precision
from .wxbs import estimate_f, night_pairs, pair_recall


def _data(s: dict) -> dict:
    return matcher_data(s, names=("synthetic0", "synthetic1"))


def synth() -> None:
    """Guided vs NN recall/precision on synthetic night pairs, with and without refinement."""
    torch.set_num_threads(1)
    confs = {
        "NN mutual": None,
        "guided r20": {"refine_guided": False, "r_search": 20},
        "guided r10": {"refine_guided": False, "r_search": 10},
        "guided r20+refine r8": {"refine_guided": True, "r_search": 20, "r_search_refined": 8},
        "guided r20+refine r4": {"refine_guided": True, "r_search": 20, "r_search_refined": 4},
        "guided r10+refine r4": {"refine_guided": True, "r_search": 10, "r_search_refined": 4},
    }
    for cn, dn in [(1.5, 3.0), (4.0, 5.0)]:
        res: dict[str, list] = {k: [] for k in confs}
        for seed in range(4):
            s = make_facade_pair(seed, corner_noise=cn, desc_noise1=dn, grid=(2, 3))
            data = _data(s)
            for k, c in confs.items():
                if c is None:
                    m0 = NearestNeighbor()(data)["matches0"][0].cpu().numpy()
                    res[k].append(recall_precision(m0, s["gt"]) + (np.nan,))
                    continue
                out = OGuL({**c, "additional_matches": False})(data)
                hs = out["diagnostics"]["homographies"]
                e = corner_error(hs[0], s["H"], s["facade_pts0"]) if len(hs) else np.nan
                res[k].append(recall_precision(out["matches0"][0].cpu().numpy(), s["gt"]) + (e,))
        print(f"corner noise {cn} px, image-1 descriptor noise {dn}:")
        for k, v in res.items():
            v = np.array(v)
            print(
                f"  {k:22s} recall {v[:, 0].mean():.3f}  precision {v[:, 1].mean():.3f}  ", end=""
            )
            print(f"H err {np.nanmean(v[:, 2]):.2f} px")


def _sift(path: Path, n: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"Cannot read image {path}")
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(img, None)
    xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))  # RootSIFT
    return xy, desc.T.astype(np.float32)


def _epi_recall(
    m0: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, gt: np.ndarray, thresh: int = 10
) -> float:
    """WxBS protocol (``benchmarks.wxbs``): MAGSAC F from the matches, recall at thresh px."""
    sel = m0 >= 0
    F = estimate_f(kp0[sel], kp1[m0[sel]])
    return pair_recall(F, gt, [thresh])[0]


_REF = {"refine_guided": True}
_NO_RATIO = {"guided_ratio_threshold": None}
# variant -> (homography: the oracle fitted on the GT or the simulated two-box one, guided conf)
WGLBS_VARIANTS = {
    "oracle r10": ("oracle", {"refine_guided": False, "r_search": 10}),
    "box-H r10": ("box", {"refine_guided": False, "r_search": 10}),
    "box-H r10 no ratio": ("box", {"refine_guided": False, "r_search": 10, **_NO_RATIO}),
    "box-H r10 mutual": ("box", {"refine_guided": False, "r_search": 10, "guided_mutual": True}),
    "box-H r10 mutual no ratio": (
        "box",
        {"refine_guided": False, "r_search": 10, "guided_mutual": True, **_NO_RATIO},
    ),
    "box-H r15": ("box", {"refine_guided": False, "r_search": 15}),
    "box-H r20": ("box", {"refine_guided": False, "r_search": 20}),
    "box-H r20+refine r6": ("box", {**_REF, "r_search": 20, "r_search_refined": 6}),
}


def _two_box_homography(
    gt: np.ndarray, H_or: np.ndarray, size: float, corner_noise: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Two window-sized quads around GT points mapped by the oracle, corners noised: (H, q0)."""
    rng = np.random.default_rng(seed)
    c = gt[rng.choice(len(gt), 2, replace=False), :2]
    sq = np.array([[-1, -1.3], [1, -1.3], [1, 1.3], [-1, 1.3]]) * size
    q0 = (c[:, None] + sq[None]).reshape(-1, 2)
    q1, _ = project(H_or, q0)
    q0n = q0 + rng.normal(0, corner_noise, q0.shape)
    q1n = q1 + rng.normal(0, corner_noise, q1.shape)
    return fit_homography(q0n, q1n), q0


def wglbs(root: Path, seeds: int = 3, corner_noise: float = 3.0, whole_image: bool = False) -> None:
    """Refinement on/off on real night pairs with a simulated two-box homography."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    if not root.is_dir():
        raise FileNotFoundError(f"WGLBS folder not found: {root}")
    names = sorted(p.split("/")[1] for p in night_pairs() if p.startswith("WGLBS/"))
    res: dict[str, list] = {k: [] for k in WGLBS_VARIANTS}
    res["NN mutual ratio .9"] = []
    box_err, refined = [], []
    for name in names:
        d = root / name
        gt = np.loadtxt(d / "corrs.txt").reshape(-1, 4)
        kp0, desc0 = _sift(d / "01.png")
        kp1, desc1 = _sift(d / "02.png")
        sim = similarity_matrix(torch.from_numpy(desc0), torch.from_numpy(desc1)).numpy()
        h0, w0 = cv2.imread(str(d / "01.png")).shape[:2]
        whole = np.array([[0, 0], [w0, 0], [w0, h0], [0, h0]], np.float64)
        H_or, _ = cv2.findHomography(gt[:, :2], gt[:, 2:], cv2.RANSAC, 15.0)
        data = {"descriptors0": torch.from_numpy(desc0)[None]}
        data["descriptors1"] = torch.from_numpy(desc1)[None]
        m_nn = NearestNeighbor({"ratio_threshold": 0.9})(data)["matches0"][0].cpu().numpy()
        res["NN mutual ratio .9"].append(_epi_recall(m_nn, kp0, kp1, gt))
        for seed in range(seeds):
            H_box, q0 = _two_box_homography(gt, H_or, 0.04 * max(w0, h0), corner_noise, seed)
            box_err.append(corner_error(H_box, H_or, gt[:, :2]))
            for k, (which, conf) in WGLBS_VARIANTS.items():
                if which == "oracle" and seed > 0:
                    continue
                H = H_or if which == "oracle" else H_box
                if which == "oracle" or whole_image:
                    region, margins = whole, {"support_margin": 0.0, "support_margin_px": 0.0}
                else:  # the paper's support: hull of the two boxes, dilated
                    region, margins = convex_hull(q0), {"support_margin": 1.0}
                conf = {"guided_ratio_threshold": 0.9, **conf, **margins}
                g = guided_matching(kp0, kp1, sim, H[None], [region], conf)
                if which == "box" and conf.get("refine_guided"):
                    refined.append(g["refined"][0])
                res[k].append(_epi_recall(g["matches0"], kp0, kp1, gt))
        print(f"{name}: done", flush=True)
    print(
        f"box-H error on GT points: median {np.median(box_err):.1f} px; "
        f"refinement accepted {np.mean(refined):.2f}"
    )
    for k, v in res.items():
        print(f"  {k:24s} mean recall@10px {np.mean(v):.3f}")


def cli(argv: list[str] | None = None) -> None:
    """ogul benchmark guided {synth,wglbs} [--root DIR]."""
    p = argparse.ArgumentParser(prog="ogul benchmark guided", description=__doc__.split("\n")[0])
    p.add_argument("what", choices=("synth", "wglbs"))
    p.add_argument("--root", type=Path, help="a WxBS WGLBS folder (wglbs)")
    p.add_argument("--seeds", type=int, default=3)
    a = p.parse_args(argv)
    if a.what == "synth":
        synth()
    elif a.root is None:
        p.error("wglbs needs --root (e.g. ../shared/data/wxbs/WGLBS)")
    else:
        wglbs(a.root, a.seeds)
