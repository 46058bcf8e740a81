"""Verification of box homographies from image evidence (beyond the paper's box IoU).

Every box homography found by object matching is a *candidate*. Each one gets a status:
verified (its guided matches may replace NN matches), unverified (it may only add matches to
features NN left unmatched), vetoed by the confident NN matches, or rejected by the evidence.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .. import logger
from ..geometry.quads import cross2d, polygon_area
from ..utils.lru import ByteLRU
from .conf import stage_defaults
from .guided import in_support, keypoint_tree
from .homography import project, translation
from .verify_kernels import (
    best_similarity,
    contrast,
    doubled_angle,
    magnitude,
    saturated,
    shifted_sums,
)

if TYPE_CHECKING:
    from .object_matching import BoxMatches

# verification's defaults (keys documented in ``ogul.conf.default_conf``)
VERIFY_DEFAULTS = stage_defaults("verification")


STATUS_VERIFIED, STATUS_UNVERIFIED, STATUS_VETOED, STATUS_REJECTED = 0, 1, 2, 3
STATUS_NAMES = {
    STATUS_VERIFIED: "verified",
    STATUS_UNVERIFIED: "unverified",
    STATUS_VETOED: "vetoed",
    STATUS_REJECTED: "rejected",
}


def candidate_diagnostics(
    cand: BoxMatches,
    status: np.ndarray,
    kept_ids: np.ndarray,
    guided: dict,
    score: np.ndarray | None = None,
    radius: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Diagnostics of every candidate homography (kept, vetoed or rejected), numpy arrays.

    ``cand`` is the BoxMatches of object matching, ``kept_ids`` the candidate index of each
    kept homography (in ``guided['homographies']``, refined where accepted).
    """
    n = len(cand)
    box_H = np.asarray(cand.homographies, np.float64).reshape(-1, 3, 3)
    final = box_H.copy()
    kept_ids = np.asarray(kept_ids, np.int64)
    gh = np.asarray(guided.get("homographies", np.zeros((0, 3, 3))), np.float64).reshape(-1, 3, 3)
    if len(gh) == len(kept_ids) and len(kept_ids):
        final[kept_ids] = gh
    return {
        "candidate_homographies": box_H,
        "candidate_final": final,
        "candidate_box_pairs": np.asarray(cand.box_pairs, np.int64).reshape(-1, 3),
        "candidate_status": np.asarray(status, np.uint8).reshape(n),
        "homography_candidate": kept_ids,
        "homography_score": (
            np.full(n, np.nan) if score is None else np.asarray(score, np.float64).reshape(n)
        ),
        "candidate_r_search": (
            np.full(n, np.nan) if radius is None else np.asarray(radius, np.float64).reshape(n)
        ),
    }


# ---------------------------------------------------------------------------------------------
# Image evidence
# ---------------------------------------------------------------------------------------------


def _gradients(gray: np.ndarray, sigma: float, norm_size: int) -> tuple[np.ndarray, ...]:
    """Sobel gradients gx, gy, their squared magnitude m², magnitude m and its local mean of
    the grey image blurred by sigma."""
    g = np.asarray(gray, np.float32)
    if sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    m2, m = magnitude(gx, gy)
    return gx, gy, m2, m, cv2.blur(m, (norm_size, norm_size))


def orientation_field(gray: np.ndarray, sigma: float = 0.5, norm_size: int = 15) -> np.ndarray:
    """Doubled-angle gradient orientation field (H, W) complex64, locally contrast-normalised.

    z = exp(2iθ)·m / (m + local mean of m): a contrast reversal (a window lit at night, dark by
    day) keeps z, and the weight saturates so that bright lights do not dominate.
    """
    gx, gy, m2, m, mean = _gradients(gray, sigma, norm_size)
    return doubled_angle(gx, gy, m2, saturated(m, mean))


def contrast_weight(gray: np.ndarray, sigma: float = 0.5, norm_size: int = 15) -> np.ndarray:
    """|orientation_field(gray)| (H, W) float32, without forming the complex field."""
    return contrast(*_gradients(gray, sigma, norm_size)[2:])


@dataclass
class ImageEvidence:
    """One image at the evidence scale: blurred grey, its orientation field and |field|²."""

    gray: np.ndarray  # (h, w) float32 at ``scale``
    field: np.ndarray  # (h, w) complex64
    scale: float
    full: np.ndarray  # (H, W) uint8, the original grey image (refinement crops it)
    power: np.ndarray | None = None  # (h, w) float32 |field|², made from field when None

    def __post_init__(self) -> None:
        """|field|² once per image (every candidate's shifts read it)."""
        if self.power is None:
            self.power = np.abs(self.field) ** 2

    @property
    def nbytes(self) -> int:
        """Bytes of its maps (the evidence cache's bound counts them)."""
        return self.gray.nbytes + self.field.nbytes + self.full.nbytes + self.power.nbytes


# where image_evidence charges its seconds ("image reading", "image maps"): a call's clock
_CHARGE: ContextVar[Callable[[str, float], None] | None] = ContextVar("ogul_charge", default=None)


@contextmanager
def charged_to(charge: Callable[[str, float], None]) -> Iterator[None]:
    """Within the block, image_evidence calls ``charge(stage, seconds)`` for its two stages."""
    token = _CHARGE.set(charge)
    try:
        yield
    finally:
        _CHARGE.reset(token)


def _charge(stage: str, t0: float) -> float:
    """Charge the seconds since t0 to ``stage`` (if a clock listens); the time now."""
    now = time.perf_counter()
    charge = _CHARGE.get()
    if charge is not None:
        charge(stage, now - t0)
    return now


def image_evidence(image: str | Path | np.ndarray, scale: float) -> ImageEvidence:
    """Evidence maps of an image (a path, or a grey / RGB array) at ``scale`` of its size."""
    from ..geometry.lines import to_gray_uint8
    from ..utils.io import read_image

    t = time.perf_counter()
    if isinstance(image, (str, Path)):
        full = read_image(image, grayscale=True)
    else:
        full = to_gray_uint8(np.asarray(image))
    t = _charge("image reading", t)
    g = full.astype(np.float32)
    if scale != 1.0:
        g = cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ev = ImageEvidence(g, orientation_field(g), float(scale), full)
    _charge("image maps", t)
    return ev


# per-process (thus per Ray worker) bound of the evidence cache: a 1024x768 image at the
# default scale 0.5 holds 0.8 MB (full grey, uint8) + 0.8 MB (grey) + 1.6 MB (field) + 0.4 MB
# (|field|²) = 3.5 MB
DEFAULT_EVIDENCE_BYTES = 256 << 20


class EvidenceCache:
    """An LRU cache of ImageEvidence by image path, bounded in bytes (``max_bytes``), so that
    an image's maps are made once per process whatever the pair order; ``reads`` counts the
    images made (misses). An unreadable image is remembered as None (logged once)."""

    def __init__(self, max_bytes: int | None = DEFAULT_EVIDENCE_BYTES, size: int = 1 << 20):
        self.items = ByteLRU(size, max_bytes)
        self.failed: set[tuple[str, float]] = set()
        self.reads = 0

    def get(self, root: str | Path, name: str, scale: float) -> ImageEvidence | None:
        """Evidence of root/name, or None (logged once) when it cannot be read."""
        key = (str(Path(root) / name), float(scale))
        if key in self.items:
            return self.items.get(key)
        if key in self.failed:
            return None
        try:
            ev = image_evidence(key[0], scale)
        except (FileNotFoundError, ValueError, cv2.error) as e:
            logger.warning(f"OGuL: no image evidence for {name!r}: {e}")
            self.failed.add(key)
            return None
        self.reads += 1
        self.items.put(key, ev)
        return ev

    def clear(self) -> None:
        """Forget every image (the next ``get`` of each reads it again)."""
        self.items = ByteLRU(self.items.size, self.items.max_bytes)
        self.failed.clear()


def dilated_polygon(hull: np.ndarray, margin_rel: float, margin_px: float) -> np.ndarray:
    """The support region of ``in_support`` as a polygon: the hull's edges moved outwards."""
    hull = np.asarray(hull, np.float64).reshape(-1, 2)
    if len(hull) < 3 or polygon_area(hull) <= 1e-9:
        pad = margin_px + margin_rel * (np.ptp(hull, axis=0).max(initial=0) if len(hull) else 0)
        lo, hi = hull.min(0) - pad, hull.max(0) + pad
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    m = margin_rel * np.sqrt(float(polygon_area(hull))) + margin_px
    e = np.roll(hull, -1, axis=0) - hull
    n = np.stack([e[:, 1], -e[:, 0]], 1) / np.maximum(np.linalg.norm(e, axis=1), 1e-12)[:, None]
    # outward normal of a positively oriented (y-down) polygon is (ey, -ex)
    a, d = hull + m * n, e  # line k: a_k + t d_k
    ap, dp = np.roll(a, 1, axis=0), np.roll(d, 1, axis=0)
    den = cross2d(dp, d)
    t = np.where(np.abs(den) > 1e-12, cross2d(a - ap, d) / np.where(den == 0, 1, den), 0.0)
    return ap + t[:, None] * dp


def orientation_scores(
    ev0: ImageEvidence, ev1: ImageEvidence, H: np.ndarray, poly0: np.ndarray, shifts: np.ndarray
) -> np.ndarray:
    """Cosine similarity of image 1's orientation field with image 0's warped by T_d·H, per
    shift d (S, 2) in image-1 pixels (row 0 should be (0, 0)); NaN where undefined.

    One warp serves every shift: T_d·H is the warp by H moved by d.
    """
    s = ev0.scale
    S = np.diag([s, s, 1.0])
    Hs = S @ np.asarray(H, np.float64) @ np.linalg.inv(S)
    out = np.full(len(shifts), np.nan)
    q, w = project(Hs, np.asarray(poly0, np.float64) * s)
    h1, w1 = ev1.field.shape
    if not (w > 0).all() or not np.isfinite(q).all():
        return out
    lo = np.maximum(np.floor(q.min(0)).astype(int), 0)
    hi = np.minimum(np.ceil(q.max(0)).astype(int), [w1 - 1, h1 - 1])
    if (hi - lo < 4).any():
        return out
    size = (int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
    Tt = translation(-lo) @ Hs
    h0, w0 = ev0.gray.shape
    mask0 = np.zeros((h0, w0), np.uint8)
    cv2.fillPoly(mask0, [np.round(np.asarray(poly0) * s).astype(np.int32)], 1)
    mask = cv2.warpPerspective(mask0, Tt, size, flags=cv2.INTER_NEAREST).astype(np.float32)
    if mask.sum() < 16:
        return out
    t = orientation_field(cv2.warpPerspective(ev0.gray, Tt, size, flags=cv2.INTER_LINEAR))
    t = t * mask
    nt = float(np.sqrt((np.abs(t) ** 2).sum()))
    d = np.round(np.asarray(shifts, np.float64) * s).astype(np.int64)
    # per shift, the part of the shifted window inside image 1 (outside: no evidence, counts
    # as 0); its sums Re(z·conj t) and |z|²·mask as numpy's float32 sums gave them
    cross, power, inside = shifted_sums(ev1.field, ev1.power, t, mask, int(lo[0]), int(lo[1]), d)
    nz = np.sqrt(power).astype(np.float64)
    return np.where(inside, cross.astype(np.float64) / np.maximum(nt * nz, 1e-9), 0.0)


# the unshifted scores of the last ``score_candidates`` call of this process: (ev0, ev1, H
# bytes, support bytes, score); refinement's "before" is one of them
_LAST_ZERO: list[tuple[ImageEvidence, ImageEvidence, bytes, bytes, float]] = []


def zero_shift_score(
    ev0: ImageEvidence, ev1: ImageEvidence, H: np.ndarray, poly0: np.ndarray
) -> float:
    """``orientation_scores(ev0, ev1, H, poly0, zeros((1, 2)))[0]``, taken from the last
    verification when it scored these images, H and support (each shift's score is computed
    on its own, so it is the same number)."""
    H, poly0 = np.asarray(H, np.float64), np.asarray(poly0, np.float64)
    key = (H.tobytes(), poly0.tobytes())
    for e0, e1, kh, kp, v in _LAST_ZERO:
        if e0 is ev0 and e1 is ev1 and (kh, kp) == key:
            return v
    return float(orientation_scores(ev0, ev1, H, poly0, np.zeros((1, 2)))[0])


# ---------------------------------------------------------------------------------------------
# Feature evidence and the shifted-projection null
# ---------------------------------------------------------------------------------------------


def similarity_scores(
    kp0: np.ndarray,
    tree1: cKDTree,
    n1: int,
    sim: np.ndarray,
    Hs: np.ndarray,
    sels: list[np.ndarray],
    shifts: np.ndarray,
    r: float,
    max_candidates: int = 8,
) -> np.ndarray:
    """(A, S): per homography Hs[a] and shift shifts[a, s], the mean over its support keypoints
    sels[a] of the best similarity within r of T_d·H(x); NaN where no keypoint has a candidate.

    All homographies and shifts go through one KD-tree query.
    """
    Hs = np.asarray(Hs, np.float64).reshape(-1, 3, 3)
    shifts = np.asarray(shifts, np.float64).reshape(len(Hs), -1, 2)
    n_h, n_s = shifts.shape[:2]
    out = np.full((n_h, n_s), np.nan)
    pts, rows, grp = [], [], []
    for a, (H, sel) in enumerate(zip(Hs, sels)):
        if len(sel) == 0:
            continue
        p, w = project(H, kp0[sel])
        good = (w > 0) & np.isfinite(p).all(1)
        if not good.any():
            continue
        p, sel = p[good], sel[good]
        pts.append((p[None] + shifts[a][:, None]).reshape(-1, 2))
        rows.append(np.tile(sel, n_s))
        grp.append(a * n_s + np.repeat(np.arange(n_s), len(sel)))
    if not pts or n1 == 0:
        return out
    pts, rows, grp = np.concatenate(pts), np.concatenate(rows), np.concatenate(grp)
    k = int(min(max_candidates, n1))
    _, j = tree1.query(pts, k=k, distance_upper_bound=r)
    j = j.reshape(len(pts), k)
    best = best_similarity(sim, rows, j, n1)
    has = (j < n1).any(1)
    cnt = np.bincount(grp[has], minlength=n_h * n_s)
    tot = np.bincount(grp[has], weights=best[has], minlength=n_h * n_s)
    return np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan).reshape(n_h, n_s)


def null_shifts(n: int, r: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) shifts of the null: directions evenly spread, lengths in [2r, 4r]."""
    ang = (np.arange(n) + rng.uniform(0, 1)) * (2 * np.pi / max(n, 1))
    mag = rng.uniform(2 * r, 4 * r, n)
    return np.stack([mag * np.cos(ang), mag * np.sin(ang)], 1)


def _median(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=0) of finite values (the middle of the sorted values, or the mean of
    the two middle ones), without np.median's overhead."""
    s = np.sort(x, axis=0)
    n = len(s)
    if n == 0:
        return np.full(s.shape[1:], np.nan)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def box_neighbours(boxes1: np.ndarray) -> np.ndarray | None:
    """(B, k) ids of each box centre's k = min(3, B) nearest box centres (itself first) in
    image 1, for ``facade_periods``; None with fewer than 2 boxes."""
    c = np.asarray(boxes1, np.float64).reshape(-1, 4, 2).mean(1)
    if len(c) < 2:
        return None
    return cKDTree(c).query(c, k=min(3, len(c)))[1]


def facade_periods(
    boxes1: np.ndarray, b1: np.ndarray, neighbours: np.ndarray | None = None
) -> np.ndarray:
    """(4, 2) shifts by one window period along the facade's rows and columns in image 1.

    From each supporting box of image 1 to its nearest detected boxes: the median horizontal-
    and vertical-ish displacements (at least 1.2 box sizes; 1.6 box sizes when none is found).
    ``neighbours``: ``box_neighbours(boxes1)``, when the caller has it.
    """
    q = np.asarray(boxes1, np.float64).reshape(-1, 4, 2)
    c = q.mean(1)
    sb = q[b1]
    e1, e3 = sb[:, 1] - sb[:, 0], sb[:, 3] - sb[:, 0]
    bw = float(_median(np.linalg.norm(e1, axis=1)))
    bh = float(_median(np.linalg.norm(e3, axis=1)))
    px, py = np.array([1.6 * bw, 0.0]), np.array([0.0, 1.6 * bh])
    if len(c) >= 2:
        nb = (box_neighbours(q) if neighbours is None else neighbours)[b1]
        k = nb.shape[1]
        disp = (c[nb[:, 1:].reshape(-1)] - np.repeat(c[b1], k - 1, 0)).reshape(-1, 2)
        horizontal = np.abs(disp[:, 0]) >= np.abs(disp[:, 1])
        hor, ver = disp[horizontal], disp[~horizontal]
        if len(hor):
            hor = hor * np.sign(hor[:, :1])
            px = _median(hor)
            px *= max(1.0, 1.2 * bw / max(np.linalg.norm(px), 1e-9))
        if len(ver):
            ver = ver * np.sign(ver[:, 1:])
            py = _median(ver)
            py *= max(1.0, 1.2 * bh / max(np.linalg.norm(py), 1e-9))
    return np.stack([px, -px, py, -py])


def _z(values: np.ndarray, n_per: int) -> tuple[float, float]:
    """(z of values[0] against the null values[1 + n_per:], its margin over the period shifts
    values[1 : 1 + n_per] in units of the null's spread)."""
    v0, per, null = values[0], values[1 : 1 + n_per], values[1 + n_per :]
    null = null[np.isfinite(null)]
    if not np.isfinite(v0) or len(null) < 3:
        return np.nan, np.nan
    sd = max(float(np.std(null)), 1e-3)
    per = per[np.isfinite(per)]
    margin = (v0 - per.max()) / sd if len(per) else np.nan
    return (v0 - float(np.mean(null))) / sd, margin


def score_candidates(
    Hs: np.ndarray,
    hulls: list[np.ndarray],
    support1: list[np.ndarray],
    boxes1: np.ndarray,
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: np.ndarray,
    conf: dict,
    ev0: ImageEvidence | None = None,
    ev1: ImageEvidence | None = None,
    skip: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Evidence of each homography (A,) against its shifted projections.

    z_feat / z_img: the guided similarity / the orientation correlation of H against the null
    of H moved by ``verify_null_shifts`` shifts of 2-4·r_search, in units of the null's
    spread; per_feat / per_img: margins over H moved by one window period (``facade_periods``).
    score: the mean of the available z; verified: score ≥ verify_min_score (with only
    min_support box pairs in ``support1``: ≥ verify_min_score_minimal, where set) and the summed
    period margins ≥ 0 (H beats its period shifts). ``skip`` (A,) bool: homographies left
    unscored (NaN, not verified; the others' scores are those of a call without it).
    """
    n = len(Hs)
    out = {k: np.full(n, np.nan) for k in ("z_feat", "z_img", "per_feat", "per_img", "score")}
    out["verified"] = np.zeros(n, bool)
    if n == 0:
        return out
    r = float(conf["r_search"])
    rng = np.random.default_rng(0)
    margin = (conf["support_margin"], conf["support_margin_px"])
    neighbours = box_neighbours(boxes1)
    n_null = int(conf["verify_null_shifts"])
    shifts, sels = [], []
    _LAST_ZERO.clear()
    skip = np.zeros(n, bool) if skip is None else np.asarray(skip, bool)
    for h in range(n):
        null = null_shifts(n_null, r, rng)  # drawn for every h: each keeps its own shifts
        if skip[h]:
            shifts.append(np.zeros((1 + 4 + n_null, 2)))
            sels.append(np.zeros(0, np.int64))
            continue
        per = facade_periods(boxes1, support1[h], neighbours)
        shifts.append(np.concatenate([np.zeros((1, 2)), per, null]))
        poly = dilated_polygon(hulls[h], *margin)
        if ev0 is not None and ev1 is not None:
            H = np.asarray(Hs[h], np.float64)
            v = orientation_scores(ev0, ev1, H, poly, shifts[h])
            out["z_img"][h], out["per_img"][h] = _z(v, len(per))
            key = (H.tobytes(), np.asarray(poly, np.float64).tobytes())
            _LAST_ZERO.append((ev0, ev1, *key, float(v[0])))
        inbox = (kp0 >= poly.min(0)).all(1) & (kp0 <= poly.max(0)).all(1)
        sel0 = np.nonzero(inbox)[0]
        sel0 = sel0[in_support(kp0[sel0], hulls[h], *margin)]
        step = int(np.ceil(len(sel0) / max(int(conf["verify_max_keypoints"]), 1)))
        sels.append(sel0[:: max(step, 1)])
    if len(kp1):
        kp1f, tree1 = keypoint_tree(kp1)
        v = similarity_scores(kp0, tree1, len(kp1f), sim, Hs, sels, np.stack(shifts), r)
        for h in np.nonzero(~skip)[0]:
            out["z_feat"][h], out["per_feat"][h] = _z(v[h], 4)
    z = np.stack([out["z_feat"], out["z_img"]], 1)
    fin = np.isfinite(z)
    out["score"] = np.where(
        fin.any(1), np.where(fin, z, 0).sum(1) / np.maximum(fin.sum(1), 1), np.nan
    )
    pm = np.nansum(np.stack([out["per_feat"], out["per_img"]], 1), 1)
    z_need = np.full(n, float(conf["verify_min_score"]))
    if conf["verify_min_score_minimal"] is not None:  # the fewest box pairs: more evidence
        minimal = np.array([len(s) for s in support1]) <= conf["min_support"]
        z_need[minimal] = float(conf["verify_min_score_minimal"])
    out["verified"] = np.nan_to_num(out["score"], nan=-np.inf) >= z_need
    out["verified"] &= pm >= 0
    return out


def guided_with_trust(
    kp0: np.ndarray,
    kp1: np.ndarray,
    sim: np.ndarray,
    Hs: np.ndarray,
    hulls: list[np.ndarray],
    conf: dict,
    verified: np.ndarray,
    used0: np.ndarray | None,
    used1: np.ndarray | None,
    mutual_nn: np.ndarray | None,
    radius: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Guided matching, verified homographies first; the unverified ones only match features
    that neither a kept match nor a mutual NN match (``mutual_nn``, matches0) uses.

    ``radius`` (H,): the search radius per homography (default ``r_search``). Same output as
    ``guided_matching`` (homography ids index ``Hs``).
    """
    from .guided import guided_matching

    n0, n1 = len(kp0), len(kp1)
    used0 = np.zeros(n0, bool) if used0 is None else np.asarray(used0, bool).copy()
    used1 = np.zeros(n1, bool) if used1 is None else np.asarray(used1, bool).copy()
    verified = np.asarray(verified, bool)
    Hs = np.asarray(Hs, np.float64).reshape(-1, 3, 3)
    out = {
        "matches0": np.full(n0, -1, np.int64),
        "scores0": np.zeros(n0, np.float32),
        "homography": np.full(n0, -1, np.int64),
        "homographies": Hs.copy(),
        "refined": np.zeros(len(Hs), np.uint8),
    }
    radius = np.full(len(Hs), float(conf["r_search"])) if radius is None else np.asarray(radius)
    groups = [(t, r) for t in (True, False) for r in np.unique(radius[verified == t])]
    for trusted, r in groups:
        ids = np.nonzero((verified == trusted) & (radius == r))[0]
        u0, u1 = used0 | (out["matches0"] >= 0), used1.copy()
        u1[out["matches0"][out["matches0"] >= 0]] = True
        if not trusted and mutual_nn is not None:
            nn = np.asarray(mutual_nn, np.int64)
            u0 |= nn >= 0
            u1[nn[nn >= 0]] = True
        c = {**conf, "r_search": float(r)}
        g = guided_matching(kp0, kp1, sim, Hs[ids], [hulls[i] for i in ids], c, u0, u1)
        new = g["matches0"] >= 0
        out["matches0"][new] = g["matches0"][new]
        out["scores0"][new] = g["scores0"][new]
        out["homography"][new] = ids[g["homography"][new]]
        out["homographies"][ids] = g["homographies"]
        out["refined"][ids] = g["refined"]
    return out


class EvidenceRanker:
    """``rank`` callback of ``match_boxes``: the evidence score of locally optimised box sets."""

    def __init__(
        self,
        q0: np.ndarray,
        q1: np.ndarray,
        kp0: np.ndarray,
        kp1: np.ndarray,
        sim: np.ndarray,
        conf: dict,
        ev0: ImageEvidence | None = None,
        ev1: ImageEvidence | None = None,
    ) -> None:
        self.q0 = np.asarray(q0, np.float64).reshape(-1, 4, 2)
        self.q1 = np.asarray(q1, np.float64).reshape(-1, 4, 2)
        self.args = (kp0, kp1, sim, conf, ev0, ev1)
        self.cache: dict[tuple, float] = {}

    def __call__(self, b0s: list[np.ndarray], b1s: list[np.ndarray]) -> np.ndarray:
        """(C,) scores (NaN for a set that cannot be fitted); repeated sets are scored once."""
        from .guided import convex_hull
        from .homography import fit_homography, homography_ok

        out = np.full(len(b0s), np.nan)
        todo, Hs, hulls, sup1 = [], [], [], []
        for c, (b0, b1) in enumerate(zip(b0s, b1s)):
            key = (tuple(np.asarray(b0).tolist()), tuple(np.asarray(b1).tolist()))
            if key in self.cache:
                out[c] = self.cache[key]
                continue
            p0 = self.q0[b0].reshape(-1, 2)
            H = fit_homography(p0, self.q1[b1].reshape(-1, 2))
            if H is None or not homography_ok(H[None], p0[None])[0]:
                self.cache[key] = np.nan
                continue
            todo.append((c, key))
            Hs.append(H)
            hulls.append(convex_hull(p0))
            sup1.append(np.asarray(b1))
        if todo:
            kp0, kp1, sim, conf, ev0, ev1 = self.args
            sc = score_candidates(np.stack(Hs), hulls, sup1, self.q1, kp0, kp1, sim, conf, ev0, ev1)
            for (c, key), v in zip(todo, sc["score"]):
                out[c] = self.cache[key] = v
        return out
