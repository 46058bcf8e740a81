"""Safety rules of OGuL's matches (issue 24), on plain numpy inputs.

``refit_guided``: a guided match is kept only if it lies within ``tol`` px of a homography
refitted on its homography's own guided matches. A box homography is a few px off the plane's
true one, so guided matching (within ``r_search`` of it) also takes near-miss features 1-3 px
from the true match; they outnumber the NN matches and pull a fitted H or F off. The refit
homography is a least-squares fit on many matches, far closer to the true plane, and the
near-misses stand out against it.
"""

from __future__ import annotations

import numpy as np

from .homography import fit_homography, transfer_errors


def refit_homography(
    H: np.ndarray, p0: np.ndarray, p1: np.ndarray, tol: float, min_matches: int = 8
) -> np.ndarray | None:
    """``H`` refitted on the pairs p0 -> p1 that agree with it, at thresholds shrinking to
    ``tol`` (8, 4, 2, 1, 1, 1 × tol); None when fewer than ``min_matches`` agree at some step."""
    Hc = np.asarray(H, np.float64)
    for thr in (8 * tol, 4 * tol, 2 * tol, tol, tol, tol):
        inl = transfer_errors(Hc, p0, p1) < thr
        if inl.sum() < max(min_matches, 4):
            return None
        Hn = fit_homography(p0[inl], p1[inl])
        if Hn is None:
            return None
        Hc = Hn
    return Hc


def refit_guided(
    kp0: np.ndarray,
    kp1: np.ndarray,
    matches0: np.ndarray,
    guided: np.ndarray,
    homography: np.ndarray,
    homographies: np.ndarray,
    tol: float,
    min_matches: int = 8,
    min_fraction: float = 0.0,
) -> np.ndarray:
    """(N0,) True for the guided matches to drop: farther than ``tol`` px from the homography
    refitted (``refit_homography``) on the guided matches of the homography that made them,
    where at least ``min_fraction`` of those lie within ``tol`` of it (else none is dropped).

    ``matches0`` (N0,) index into kp1 or -1; ``guided`` (N0,) bool, a guided match;
    ``homography`` (N0,) the id into ``homographies`` (H,3,3) of a guided match.
    """
    kp0, kp1 = np.asarray(kp0, np.float64), np.asarray(kp1, np.float64)
    m0 = np.asarray(matches0, np.int64)
    guided = np.asarray(guided, bool) & (m0 >= 0)
    hid = np.asarray(homography, np.int64)
    drop = np.zeros(len(m0), bool)
    for h in np.unique(hid[guided]):
        rows = np.nonzero(guided & (hid == h))[0]
        p0, p1 = kp0[rows], kp1[m0[rows]]
        Hr = refit_homography(homographies[h], p0, p1, tol, min_matches)
        if Hr is None:
            continue
        far = transfer_errors(Hr, p0, p1) >= tol
        if np.mean(~far) >= min_fraction:
            drop[rows] = far
    return drop


def apply_guided_refit(g: dict, kp0: np.ndarray, kp1: np.ndarray, conf: dict) -> dict:
    """Guided-matching output ``g`` (matches0, scores0, homography, homographies) without the
    matches ``refit_guided`` drops at ``conf['guided_refit_px']`` (unchanged when None; the
    flat OGuL conf, keys of ``ogul.conf``'s ``guided`` group)."""
    tol = conf.get("guided_refit_px")
    if tol is None:
        return g
    m0 = np.asarray(g["matches0"])
    drop = refit_guided(
        kp0,
        kp1,
        m0,
        m0 >= 0,
        g["homography"],
        np.asarray(g["homographies"], np.float64).reshape(-1, 3, 3),
        float(tol),
        int(conf["refit_min_matches"]),
        float(conf["refit_min_fraction"]),
    )
    if not drop.any():
        return g
    out = {**g, "matches0": m0.copy(), "homography": np.asarray(g["homography"]).copy()}
    out["scores0"] = np.asarray(g["scores0"]).copy()
    out["matches0"][drop], out["homography"][drop], out["scores0"][drop] = -1, -1, 0
    return out
