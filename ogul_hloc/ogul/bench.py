"""Quick measurements of the OGuL matcher (not tests).

python -m ogul_hloc.ogul.bench synth    # guided vs NN recall, refinement on/off (synthetic)
python -m ogul_hloc.ogul.bench wglbs    # refinement on/off on the real WGLBS night pairs

(OGuL versus NN run time: ``ogul benchmark speed``.)
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from ..benchmarks.wxbs import NIGHT_PAIRS as WXBS_NIGHT_PAIRS
from ..benchmarks.wxbs import estimate_f, pair_recall
from ..matchers.nearest_neighbor import NearestNeighbor
from ..matchers.ogul import OGuL
from .guided import convex_hull, guided_matching, similarity_matrix
from .homography import corner_error, fit_homography, project
from .synthetic import make_facade_pair, matcher_data, recall_precision

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
NIGHT_PAIRS = sorted(p.split("/")[1] for p in WXBS_NIGHT_PAIRS if p.startswith("WGLBS/"))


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
                    m0 = NearestNeighbor()(data)["matches0"][0].numpy()
                    res[k].append(recall_precision(m0, s["gt"]) + (np.nan,))
                    continue
                out = OGuL({**c, "additional_matches": False})(data)
                hs = out["diagnostics"]["homographies"]
                e = corner_error(hs[0], s["H"], s["facade_pts0"]) if len(hs) else np.nan
                res[k].append(recall_precision(out["matches0"][0].numpy(), s["gt"]) + (e,))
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


def _epi_recall(m0: np.ndarray, kp0, kp1, gt: np.ndarray, thresh: int = 10) -> float:
    """WxBS protocol (``benchmarks.wxbs``): MAGSAC F from the matches, recall at thresh px."""
    sel = m0 >= 0
    F = estimate_f(kp0[sel], kp1[m0[sel]])
    return pair_recall(F, gt, [thresh])[0]


def wglbs(seeds: int = 3, corner_noise: float = 3.0, whole_image: bool = False) -> None:
    """Refinement on/off on real night pairs with a simulated two-box homography."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    root = SHARED / "data" / "wxbs" / "WGLBS"
    if not root.exists():
        print(f"{root} not found")
        return
    ref = {"refine_guided": True}
    no_ratio = {"guided_ratio_threshold": None}
    variants = {
        "oracle r10": ("oracle", {"refine_guided": False, "r_search": 10}),
        "box-H r10": ("box", {"refine_guided": False, "r_search": 10}),
        "box-H r10 no ratio": ("box", {"refine_guided": False, "r_search": 10, **no_ratio}),
        "box-H r10 mutual": (
            "box",
            {"refine_guided": False, "r_search": 10, "guided_mutual": True},
        ),
        "box-H r10 mutual no ratio": (
            "box",
            {"refine_guided": False, "r_search": 10, "guided_mutual": True, **no_ratio},
        ),
        "box-H r15": ("box", {"refine_guided": False, "r_search": 15}),
        "box-H r20": ("box", {"refine_guided": False, "r_search": 20}),
        "box-H r20+refine r6": ("box", {**ref, "r_search": 20, "r_search_refined": 6}),
    }
    res: dict[str, list] = {k: [] for k in variants}
    res["NN mutual ratio .9"] = []
    box_err, refined = [], []
    for name in NIGHT_PAIRS:
        d = root / name
        gt = np.loadtxt(d / "corrs.txt").reshape(-1, 4)
        kp0, desc0 = _sift(d / "01.png")
        kp1, desc1 = _sift(d / "02.png")
        sim_t = similarity_matrix(torch.from_numpy(desc0), torch.from_numpy(desc1))
        sim = sim_t.numpy()
        img0 = cv2.imread(str(d / "01.png"))
        h0, w0 = img0.shape[:2]
        whole = np.array([[0, 0], [w0, 0], [w0, h0], [0, h0]], np.float64)
        H_or, _ = cv2.findHomography(gt[:, :2], gt[:, 2:], cv2.RANSAC, 15.0)
        nn = NearestNeighbor({"ratio_threshold": 0.9})
        m_nn = nn(
            {
                "descriptors0": torch.from_numpy(desc0)[None],
                "descriptors1": torch.from_numpy(desc1)[None],
            }
        )["matches0"][0].numpy()
        res["NN mutual ratio .9"].append(_epi_recall(m_nn, kp0, kp1, gt))
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            # two window-sized quads around GT points, mapped by the oracle, corners noised
            c = gt[rng.choice(len(gt), 2, replace=False), :2]
            sz = 0.04 * max(w0, h0)
            sq = np.array([[-1, -1.3], [1, -1.3], [1, 1.3], [-1, 1.3]]) * sz
            q0 = (c[:, None] + sq[None]).reshape(-1, 2)
            q1, _ = project(H_or, q0)
            q0n = q0 + rng.normal(0, corner_noise, q0.shape)
            q1n = q1 + rng.normal(0, corner_noise, q1.shape)
            H_box = fit_homography(q0n, q1n)
            box_err.append(corner_error(H_box, H_or, gt[:, :2]))
            for k, (which, conf) in variants.items():
                if which == "oracle" and seed > 0:
                    continue
                H = H_or if which == "oracle" else H_box
                if which == "oracle" or whole_image:
                    region, margins = whole, {"support_margin": 0.0, "support_margin_px": 0.0}
                else:  # the paper's support: hull of the two boxes, dilated
                    region, margins = convex_hull(q0), {"support_margin": 1.0}
                g = guided_matching(
                    kp0,
                    kp1,
                    sim,
                    H[None],
                    [region],
                    {"guided_ratio_threshold": 0.9, **conf, **margins},
                )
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


if __name__ == "__main__":
    {"synth": synth, "wglbs": wglbs}[sys.argv[1] if len(sys.argv) > 1 else "synth"]()
