"""Synthetic planar-facade image pairs with exact ground truth, for tests and benchmarks."""

from __future__ import annotations

import numpy as np

from ..ogul.homography import project


def _unit(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def _facade_to_image(rng: np.random.Generator, size: tuple[int, int], jitter: float) -> np.ndarray:
    """A homography from facade coordinates [0,1]^2 onto most of a (W, H) image."""
    w, h = size
    base = np.array([[0.12, 0.1], [0.88, 0.1], [0.88, 0.9], [0.12, 0.9]]) * [w, h]
    dst = base + rng.uniform(-jitter, jitter, (4, 2)) * [w, h]
    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    import cv2

    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(
        np.float64
    )


def _window_boxes(
    rng: np.random.Generator,
    G0: np.ndarray,
    G1: np.ndarray,
    grid: tuple[int, int],
    corner_noise: float,
    box_desc_noise: float,
    n_distractors: int,
    image_size: tuple[int, int],
) -> dict:
    """Window quads of a facade grid in both images (corners noised) plus distractor boxes,
    64-D box descriptors, image-1 boxes shuffled; box_gt (M,2) pairs the windows."""
    rows, cols = grid
    u0 = (np.arange(cols) + 0.25) / cols
    v0 = (np.arange(rows) + 0.2) / rows
    uu, vv = np.meshgrid(u0, v0)
    du, dv = 0.5 / cols, 0.55 / rows
    tl = np.stack([uu.ravel(), vv.ravel()], 1)
    rect = np.stack([tl, tl + [du, 0], tl + [du, dv], tl + [0, dv]], 1)  # (M,4,2) facade
    m = len(rect)
    q0, _ = project(G0, rect.reshape(-1, 2))
    q1, _ = project(G1, rect.reshape(-1, 2))
    q0 = q0.reshape(m, 4, 2) + rng.normal(0, corner_noise, (m, 4, 2))
    q1 = q1.reshape(m, 4, 2) + rng.normal(0, corner_noise, (m, 4, 2))
    e = _unit(rng.normal(size=(64, m)))
    bd0 = _unit(e + box_desc_noise * _unit(rng.normal(size=(64, m))))
    bd1 = _unit(e + box_desc_noise * _unit(rng.normal(size=(64, m))))

    def distractors(n: int) -> np.ndarray:
        c = rng.uniform([50, 50], [image_size[0] - 50, image_size[1] - 50], (n, 1, 2))
        s = rng.uniform(15, 40, (n, 1, 1))
        return c + s * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)[None]

    q0 = np.concatenate([q0, distractors(n_distractors)])
    q1 = np.concatenate([q1, distractors(n_distractors)])
    bd0 = np.concatenate([bd0, _unit(rng.normal(size=(64, n_distractors)))], 1)
    bd1 = np.concatenate([bd1, _unit(rng.normal(size=(64, n_distractors)))], 1)
    perm = rng.permutation(len(q1))  # shuffle image-1 boxes
    return {
        "q0": q0,
        "q1": q1[perm],
        "bd0": bd0,
        "bd1": bd1[:, perm],
        "box_gt": np.stack([np.arange(m), np.argsort(perm)[:m]], 1),
        "win0": np.arange(len(q0)) < m,
        "win1": perm < m,
    }


def _keypoints(
    rng: np.random.Generator,
    G0: np.ndarray,
    G1: np.ndarray,
    image_size: tuple[int, int],
    n_points: int,
    n_clutter: int,
    kp_noise: float,
    desc_dim: int,
    desc_noise0: float,
    desc_noise1: float,
) -> dict:
    """Facade points seen in both images plus clutter in each, shuffled; gt (n_points, 2)."""
    fp = rng.uniform(0, 1, (n_points, 2))
    k0, _ = project(G0, fp)
    k1, _ = project(G1, fp)
    k0 = k0 + rng.normal(0, kp_noise, k0.shape)
    k1 = k1 + rng.normal(0, kp_noise, k1.shape)
    c0 = rng.uniform([0, 0], image_size, (n_clutter, 2))
    c1 = rng.uniform([0, 0], image_size, (n_clutter, 2))
    d = _unit(rng.normal(size=(desc_dim, n_points)))
    d0 = _unit(d + desc_noise0 * _unit(rng.normal(size=d.shape)))
    d1 = _unit(d + desc_noise1 * _unit(rng.normal(size=d.shape)))
    kp0 = np.concatenate([k0, c0])
    kp1 = np.concatenate([k1, c1])
    desc0 = np.concatenate([d0, _unit(rng.normal(size=(desc_dim, n_clutter)))], 1)
    desc1 = np.concatenate([d1, _unit(rng.normal(size=(desc_dim, n_clutter)))], 1)
    p0, p1 = rng.permutation(len(kp0)), rng.permutation(len(kp1))
    inv0, inv1 = np.argsort(p0), np.argsort(p1)
    return {
        "kp0": kp0[p0].astype(np.float32),
        "kp1": kp1[p1].astype(np.float32),
        "desc0": desc0[:, p0].astype(np.float32),
        "desc1": desc1[:, p1].astype(np.float32),
        "gt": np.stack([inv0[:n_points], inv1[:n_points]], 1),
    }


def _objects(
    rng: np.random.Generator,
    q: np.ndarray,
    bd: np.ndarray,
    G: np.ndarray,
    K: np.ndarray,
    is_window: np.ndarray,
    vp_noise_deg: float,
) -> dict:
    """Object-store dict of one image; VPs noised on the Gaussian sphere of camera K."""
    v = np.stack([G @ [0.0, 1.0, 0.0], G @ [1.0, 0.0, 0.0]]) @ np.linalg.inv(K).T
    v = _unit(v, axis=1)
    v = _unit(v + np.radians(vp_noise_deg) * rng.normal(size=v.shape), axis=1)
    n = len(q)
    return {
        "boxes": q.astype(np.float32),
        "box_scores": np.ones(n, np.float32),
        "box_source": np.zeros(n, np.uint8),
        "box_descriptors": bd.astype(np.float32),
        "vps": _unit(v @ K.T, axis=1),
        "vp_kinds": np.array([0, 1], np.int8),
        "box_vps": np.where(is_window[:, None], np.array([[0, 1]]), -1).astype(np.int16),
        "box_plane": np.where(is_window, 0, -1).astype(np.int16),
    }


def make_facade_pair(
    seed: int = 0,
    image_size: tuple[int, int] = (1024, 768),
    grid: tuple[int, int] = (4, 6),
    corner_noise: float = 1.5,
    n_distractors: int = 4,
    n_points: int = 3000,
    n_clutter: int = 1000,
    kp_noise: float = 0.5,
    desc_dim: int = 128,
    desc_noise0: float = 0.3,
    desc_noise1: float = 3.0,
    box_desc_noise: float = 0.5,
    vp_noise_deg: float = 0.5,
    perspective: float = 0.08,
) -> dict:
    """One facade seen by two views: window quads, VPs, keypoints, descriptors, GT matches.

    Descriptors of image 1 are normalize(d + desc_noise1·u) for the true descriptor d and a
    random unit u (night-like when desc_noise1 is large). Returns a dict with H (true
    image-0-to-image-1 homography), objects0/1 (object-store layout), kp0/1 (N,2),
    desc0/1 (D,N) float32, gt (M,2) index pairs, and facade_pts0 (points for H error).
    """
    rng = np.random.default_rng(seed)
    G0 = _facade_to_image(rng, image_size, perspective)
    G1 = _facade_to_image(rng, image_size, perspective)
    H = G1 @ np.linalg.inv(G0)
    H /= H[2, 2]
    b = _window_boxes(rng, G0, G1, grid, corner_noise, box_desc_noise, n_distractors, image_size)
    kp = _keypoints(
        rng, G0, G1, image_size, n_points, n_clutter, kp_noise, desc_dim, desc_noise0, desc_noise1
    )
    f = float(max(image_size))
    K = np.array([[f, 0, image_size[0] / 2], [0, f, image_size[1] / 2], [0, 0, 1]])
    objects0 = _objects(rng, b["q0"], b["bd0"], G0, K, b["win0"], vp_noise_deg)
    objects1 = _objects(rng, b["q1"], b["bd1"], G1, K, b["win1"], vp_noise_deg)
    return {
        "H": H,
        "objects0": objects0,
        "objects1": objects1,
        "box_gt": b["box_gt"],
        **kp,
        "facade_pts0": project(G0, rng.uniform(0, 1, (200, 2)))[0],
        "image_size": image_size,
    }


def matcher_data(
    pair: dict, objects: bool = True, names: tuple[str, str] = ("a.png", "b.png")
) -> dict:
    """The matcher data dict (hloc layout, batch 1) of a ``make_facade_pair`` result."""
    import torch

    w, h = pair["image_size"]
    data = {"name0": names[0], "name1": names[1]}
    for i in (0, 1):
        n = len(pair[f"kp{i}"])
        data[f"keypoints{i}"] = torch.from_numpy(pair[f"kp{i}"])[None]
        data[f"descriptors{i}"] = torch.from_numpy(pair[f"desc{i}"])[None]
        data[f"scores{i}"] = torch.ones(1, n)
        data[f"image_size{i}"] = torch.tensor([[w, h]], dtype=torch.float32)
        if objects:
            data[f"objects{i}"] = pair[f"objects{i}"]
    return data


def recall_precision(matches0: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """Recall of GT pairs and precision of matches (a match is correct if it is a GT pair)."""
    matches0 = np.asarray(matches0)
    correct = matches0[gt[:, 0]] == gt[:, 1]
    n = int((matches0 >= 0).sum())
    return float(correct.mean()) if len(gt) else 0.0, float(correct.sum() / max(n, 1))


def make_anchor_pair(
    seed: int = 0,
    image_size: tuple[int, int] = (1024, 768),
    corner_noise: float = 1.0,
    miss_rate: float = 0.1,
    n_distractors: int = 3,
    box_desc_noise: float = 0.3,
    perspective: float = 0.06,
) -> dict:
    """A window grid with a door and a shop sign on its ground floor, seen partly by two views.

    Each view sees all columns or all but one at an end (a one-column shift of the grid then
    supports about as many windows as the truth), misses each box with ``miss_rate``,
    and adds distractor windows; window descriptors are alike (a facade's windows look alike),
    the door's and the sign's their own. Returns H (image 0 to 1), objects0/1 with
    ``box_class`` (utils.classes indices), box_gt (M,2) true box pairs and facade_pts0 (GT
    points of the facade in image 0 for transfer errors), as ``make_facade_pair``.
    """
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(2, 5)), int(rng.integers(5, 10))
    door, sign = rng.choice(cols, 2, replace=False)
    # facade units: a cell is 1 x 1 of a (cols x rows+1) facade; the ground floor is row `rows`
    items = [((c + 0.25, r + 0.2, 0.5, 0.55), 0) for r in range(rows) for c in range(cols)]
    items += [((c + 0.25, rows + 0.35, 0.5, 0.5), 0) for c in range(cols) if c not in (door, sign)]
    items += [((door + 0.3, rows + 0.15, 0.4, 0.85), 1), ((sign + 0.05, rows + 0.05, 0.9, 0.2), 2)]
    items += [((sign + 0.2, rows + 0.4, 0.6, 0.5), 0)]  # the shop window under the sign
    rect = np.array([[[u, v], [u + w, v], [u + w, v + h], [u, v + h]] for (u, v, w, h), _ in items])
    cls = np.array([c for _, c in items], np.int8)
    e = _unit(rng.normal(size=(64, 3)))  # one look per class, each box a noisy copy
    out: dict = {"classes": cls}
    views = []
    for _ in range(2):
        width = cols - int(rng.integers(0, 2))  # all columns, or all but the first or last
        start = int(rng.integers(0, cols - width + 1))
        # the facade part seen maps onto most of the image
        G = _facade_to_image(rng, image_size, perspective)
        S = np.array([[1 / width, 0, -start / width], [0, 1 / (rows + 1), 0], [0, 0, 1]])
        G = G @ S
        seen = (rect[:, :, 0].min(1) >= start) & (rect[:, :, 0].max(1) <= start + width)
        seen &= rng.random(len(rect)) >= miss_rate
        ids = np.nonzero(seen)[0]
        q = project(G, rect[ids].reshape(-1, 2))[0].reshape(-1, 4, 2)
        q = q + rng.normal(0, corner_noise, q.shape)
        d = _unit(e[:, cls[ids]] + box_desc_noise * _unit(rng.normal(size=(64, len(ids)))))
        c = rng.uniform([80, 80], [image_size[0] - 80, image_size[1] - 80], (n_distractors, 1, 2))
        sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)[None]
        q = np.concatenate([q, c + rng.uniform(15, 40, (n_distractors, 1, 1)) * sq])
        d = np.concatenate([d, _unit(e[:, [0] * n_distractors])], 1)
        ids = np.concatenate([ids, -1 - np.arange(n_distractors)])
        perm = rng.permutation(len(q))
        q, d, ids = q[perm], d[:, perm], ids[perm]
        n = len(q)
        views.append(
            (
                G,
                ids,
                (start, start + width),
                {
                    "boxes": q.astype(np.float32),
                    "box_scores": np.ones(n, np.float32),
                    "box_source": np.zeros(n, np.uint8),
                    "box_descriptors": d.astype(np.float32),
                    "box_class": np.where(ids >= 0, cls[np.maximum(ids, 0)], 0).astype(np.int8),
                },
            )
        )
    (G0, ids0, span0, o0), (G1, ids1, span1, o1) = views
    H = G1 @ np.linalg.inv(G0)
    pos1 = {int(i): j for j, i in enumerate(ids1) if i >= 0}
    gt = [(i, pos1[int(b)]) for i, b in enumerate(ids0) if b >= 0 and int(b) in pos1]
    # GT points: the facade part both views see
    lo, hi = max(span0[0], span1[0]), min(span0[1], span1[1])
    fp = np.c_[rng.uniform(lo, max(hi, lo + 1e-3), 200), rng.uniform(0, rows + 1, 200)]
    out.update(
        {
            "H": H / H[2, 2],
            "objects0": o0,
            "objects1": o1,
            "box_gt": np.array(gt, np.int64).reshape(-1, 2),
            "facade_pts0": project(G0, fp)[0],
            "image_size": image_size,
        }
    )
    return out
