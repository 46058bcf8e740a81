"""What the plain NN matches say about the box homographies: the appearance veto, and the NN
matches OGuL keeps before its guided matches.

``conf`` is OGuL's flat conf (``ogul.conf.flat_conf``).
"""

from __future__ import annotations

import numpy as np
import torch

from ..utils.nn import mutual_check, select_matches
from .guided import in_support


def full_nn(
    top: tuple[torch.Tensor, ...] | None, n0: int, ratio: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual NN matches0 on the full matrix: with the ratio test ``ratio``, and without.

    Both come from ``top``, one top-2 pass over the rows and the columns of the similarity
    (``utils.nn.topk_rows_cols``; None: no match).
    """
    if top is None:
        none = -np.ones(n0, np.int64)
        return none, none.copy()
    row_s, row_i, col_s, col_i = top
    out = []
    for r, k in ((ratio, 2), (None, 1)):
        m0, _ = select_matches(row_s[:, :k], row_i[:, :k], r, None)
        m1, _ = select_matches(col_s[:, :k], col_i[:, :k], r, None)
        out.append(mutual_check(m0, m1).numpy())
    return out[0], out[1]


def agreement(
    p0: np.ndarray, p1: np.ndarray, H: np.ndarray, hull: np.ndarray, conf: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Per match p0 -> p1: inside H's support, and |H(p0) - p1| in px (inf if undefined)."""
    inside = in_support(p0, hull, conf["support_margin"], conf["support_margin_px"])
    q = np.concatenate([p0, np.ones((len(p0), 1))], 1) @ np.asarray(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(q[:, :2] / q[:, 2:3] - p1, axis=1)
    return inside, np.nan_to_num(err, nan=np.inf)


def appearance_veto(
    kp0: np.ndarray, kp1: np.ndarray, m: np.ndarray, Hs: np.ndarray, hulls: list, conf: dict
) -> np.ndarray:
    """(H,) True for homographies that most confident NN matches ``m`` in their support reject."""
    idx = np.nonzero(m >= 0)[0]
    veto = np.zeros(len(Hs), bool)
    if len(idx) < conf["nn_check_min_matches"]:
        return veto
    p0, p1 = kp0[idx], kp1[m[idx]]
    for h, (H, hull) in enumerate(zip(Hs, hulls)):
        inside, err = agreement(p0, p1, H, hull, conf)
        if inside.sum() < conf["nn_check_min_matches"]:
            continue
        frac = float(np.mean(err[inside] < conf["nn_check_radius"]))
        veto[h] = frac < conf["nn_check_min_fraction"]
    return veto


def kept_nn(
    kp0: np.ndarray,
    kp1: np.ndarray,
    conf_nn: np.ndarray,
    mut_nn: np.ndarray,
    Hs: np.ndarray,
    hulls: list,
    conf: dict,
) -> np.ndarray:
    """NN matches0 kept before guided matching: the confident ones plus the mutual ones that
    a kept homography agrees with (with ``keep_mutual_nn``: every mutual one). With
    ``keep_mutual_nn_above`` f, every mutual one in the support of a homography that at least
    the share f of the mutual ones there agree with (and ``nn_check_min_matches`` of them are
    there): where the plain matches are that reliable, guided ones only fill in."""
    if conf["keep_mutual_nn"]:
        return np.where(mut_nn >= 0, mut_nn, conf_nn)
    out = conf_nn.copy()
    idx = np.nonzero((mut_nn >= 0) & (out < 0))[0]
    if len(idx) == 0:
        return out
    above = conf["keep_mutual_nn_above"]
    # with ``above``, the share is taken over every mutual match, the confident ones too
    pts = np.nonzero(mut_nn >= 0)[0] if above is not None else idx
    p0, p1 = kp0[pts], kp1[mut_nn[pts]]
    keep = np.zeros(len(pts), bool)
    for H, hull in zip(Hs, hulls):
        inside, err = agreement(p0, p1, H, hull, conf)
        ok = inside & (err < conf["r_search"])
        keep |= ok
        if above is not None and inside.sum() >= conf["nn_check_min_matches"]:
            if ok[inside].mean() >= above:
                keep |= inside
    sel = pts[keep & (out[pts] < 0)]
    out[sel] = mut_nn[sel]
    return out


def keeps_nn(conf: dict) -> bool:
    """Whether NN matches are kept before guided matching (they are additional matches)."""
    keep = conf["keep_confident_nn"] or conf["keep_mutual_nn"]
    return bool(keep and conf["additional_matches"])
