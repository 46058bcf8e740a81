"""The compiled box stage against independent ground truth: OpenCV's convex IoU, brute-force
scoring of random homographies (parts of the boxes behind the camera or on the line at
infinity), the iterated mutual best, LAPACK's condition number; and its warm-up."""

from __future__ import annotations

import cv2
import numpy as np

from ogul_hloc.benchmarks import speed
from ogul_hloc.geometry.quads import quad_iou, quad_iou_pairs
from ogul_hloc.ogul import box_kernels, homography_kernels
from ogul_hloc.ogul.homography import (
    fit_homographies,
    homography_from_quads,
    homography_ok,
    project,
)
from ogul_hloc.ogul.object_matching import greedy_one_to_one, match_boxes, score_hypotheses
from ogul_hloc.synth.facade_pair import make_facade_pair

SQUARE = np.array([[-1.0, -1], [1, -1], [1, 1], [-1, 1]])


def _cv2_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two convex quads by OpenCV."""
    a32, b32 = np.float32(a), np.float32(b)
    inter, _ = cv2.intersectConvexConvex(a32, b32)
    return inter / (cv2.contourArea(a32) + cv2.contourArea(b32) - inter)


def _random_quads(rng, n: int) -> np.ndarray:
    """Convex CCW quads: squares under random homographies that keep them in front."""
    c = rng.uniform(0, 100, (n, 1, 2))
    q = c + rng.uniform(5, 30, (n, 1, 1)) * SQUARE + rng.normal(0, 3, (n, 4, 2))
    return q


def test_iou_equals_opencv_on_random_flipped_and_degenerate_quads():
    rng = np.random.default_rng(0)
    a, b = _random_quads(rng, 3000), _random_quads(rng, 3000)
    b[:1500] = a[:1500] + rng.normal(0, 4, (1500, 4, 2))  # mostly overlapping
    b[1500:1600] = a[1500:1600]  # identical
    b[1600:1700, :, 0] = a[1600:1700, :, 0] + (a[1600:1700, 1:2, 0] - a[1600:1700, :1, 0])  # abut
    convex = np.array([cv2.isContourConvex(np.float32(q)) for q in np.concatenate([a, b])])
    keep = convex[:3000] & convex[3000:]
    a, b = a[keep], b[keep]
    want = np.array([_cv2_iou(x, y) for x, y in zip(a, b)])
    got = quad_iou_pairs(a, b)
    assert (want > 0.3).sum() > 1000 and np.abs(got - want).max() < 1e-4
    assert np.allclose(got[np.all(a == b, axis=(1, 2))], 1.0)
    # either orientation and any corner order (quad_iou); collinear and zero-area quads: 0
    flipped = a[:200, ::-1]
    assert np.allclose(np.diag(quad_iou(flipped, b[:200], any_order=True)), want[:200], atol=1e-4)
    line = np.array([[[0.0, 0], [10, 0], [20, 0], [30, 0]], [[5.0, 5], [5, 5], [5, 5], [5, 5]]])
    assert (quad_iou(line, a[:50], valid_only=True) == 0).all()


def _homographies(rng, n: int) -> np.ndarray:
    """Near-identity homographies, a third of them with the line at infinity through the
    boxes (w < 0 for some corners), and two with w = 0 exactly at a corner."""
    H = np.eye(3) + rng.normal(0, 0.02, (n, 3, 3))
    H[:, :2, 2] = rng.normal(0, 4, (n, 2))
    H[:, 2, :2] = rng.normal(0, 2e-4, (n, 2))
    cut = rng.random(n) < 0.33
    H[cut, 2, :2] = rng.normal(0, 1, (cut.sum(), 2)) * 0.02
    H[cut, 2, 2] = -H[cut, 2, :2] @ np.array([50.0, 50.0])  # w = 0 on a line through (50, 50)
    H[0] = np.eye(3)
    H[0, 2] = [-1 / 64, 0.0, 1.0]  # w = 0 at x = 64 (box corners), behind beyond
    H[1] = np.eye(3)
    H[1, 2] = [0.0, -1 / 64, 1.0]
    return H


def test_score_hypotheses_equals_brute_force_on_random_homographies():
    rng = np.random.default_rng(1)
    gx, gy = np.meshgrid(np.arange(8) * 13.0 + 7, np.arange(8) * 13.0 + 7)
    q0 = np.stack([gx.ravel(), gy.ravel()], 1)[:, None] + 5.0 * SQUARE  # corners at x, y = 64
    q1 = q0 + rng.normal(0, 1.0, q0.shape)
    H = _homographies(rng, 60)
    hyp, i0, i1, iou = score_hypotheses(H, q0, q1, 0.5)
    got = dict(zip(zip(hyp.tolist(), i0.tolist(), i1.tolist()), iou.tolist()))
    assert list(got) == sorted(got)
    want = {}
    for h in range(len(H)):
        pq, w = project(H[h], q0)
        e = np.roll(pq, -1, 1) - pq
        turns = e[..., 0] * np.roll(e[..., 1], -1, 1) - e[..., 1] * np.roll(e[..., 0], -1, 1)
        front = (w > 0).all(1) & (turns > 1e-6).all(1)  # not behind, flipped or non-convex
        near = np.abs(pq.mean(1)[:, None] - q1.mean(1)[None]).max(-1) < 8
        for a, b in zip(*np.nonzero(near & front[:, None])):
            want[(h, a, b)] = _cv2_iou(pq[a], q1[b])
    sure = {k for k, v in want.items() if v > 0.5 + 1e-5}
    assert len(sure) > 300 and sure <= set(got)
    assert all(want[k] > 0.5 - 1e-5 and abs(want[k] - v) < 1e-4 for k, v in got.items())
    assert set(hyp.tolist()) & {0, 1}  # partly in front: the boxes in front still support


def _mutual_best(hyp, i0, i1, iou, n_hyp, m0, m1) -> np.ndarray:
    """The iterated mutual best (ties: the earlier pair), per hypothesis."""
    keep, alive = np.zeros(len(hyp), bool), np.ones(len(hyp), bool)
    rank = np.empty(len(hyp), np.int64)
    rank[np.lexsort((np.arange(len(hyp)), -iou))] = np.arange(len(hyp))
    while alive.any():
        best0, best1 = np.full(n_hyp * m0, len(hyp)), np.full(n_hyp * m1, len(hyp))
        np.minimum.at(best0, (hyp * m0 + i0)[alive], rank[alive])
        np.minimum.at(best1, (hyp * m1 + i1)[alive], rank[alive])
        dom = alive & (best0[hyp * m0 + i0] == rank) & (best1[hyp * m1 + i1] == rank)
        keep |= dom
        used0, used1 = np.zeros(n_hyp * m0, bool), np.zeros(n_hyp * m1, bool)
        used0[(hyp * m0 + i0)[dom]] = used1[(hyp * m1 + i1)[dom]] = True
        alive &= ~used0[hyp * m0 + i0] & ~used1[hyp * m1 + i1]
    return keep


def test_greedy_one_to_one_is_the_iterated_mutual_best_with_ties():
    rng = np.random.default_rng(2)
    for trial in range(30):
        n, nh, m0, m1 = int(rng.integers(1, 300)), 4, 12, 10
        hyp, i0, i1 = rng.integers(0, nh, n), rng.integers(0, m0, n), rng.integers(0, m1, n)
        iou = np.round(rng.uniform(0.5, 1, n), 1 + trial % 3)  # many ties
        got = greedy_one_to_one(hyp, i0, i1, iou, nh, m0, m1)
        assert np.array_equal(got, _mutual_best(hyp, i0, i1, iou, nh, m0, m1))
        for h in range(nh):  # one-to-one per hypothesis
            sel = got & (hyp == h)
            assert len(set(i0[sel])) == sel.sum() == len(set(i1[sel]))


def test_homography_ok_against_lapack_and_its_rules():
    rng = np.random.default_rng(3)
    n = 4000
    H = np.eye(3) * rng.uniform(0.05, 12, (n, 1, 1)) + rng.normal(0, 0.3, (n, 3, 3))
    H[:, 2] = [0, 0, 1] + rng.normal(0, 1, (n, 3)) * [3e-3, 3e-3, 0.3]
    pts = rng.uniform(0, 200, (n, 6, 2))
    got = homography_ok(H, pts)
    w = np.einsum("bj,bnj->bn", H[:, 2], np.concatenate([pts, np.ones((n, 6, 1))], -1))
    detj = np.linalg.det(H)[:, None] / w**3
    p1, _ = project(H, pts)
    cond = []
    for h, a, b in zip(H, pts, p1):  # Hartley frames by hand, singular values by LAPACK
        t = [np.diag([1.0, 1, 1]) for _ in range(2)]
        for k, p in enumerate((a, b)):
            c = p.mean(0)
            s = np.sqrt(2) / np.linalg.norm(p - c, axis=1).mean()
            t[k] = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])
        sv = np.linalg.svd(t[1] @ h @ np.linalg.inv(t[0]), compute_uv=False)
        cond.append(sv[0] / sv[-1])
    scale = np.sqrt(np.abs(detj))
    want = ((w > 0).all(1) | (w < 0).all(1)) & (detj > 0).all(1)
    want &= (scale < 8).all(1) & (scale > 1 / 8).all(1) & (np.array(cond) < 50)
    assert 0.2 < want.mean() < 0.8 and np.array_equal(got, want)
    assert not homography_ok(np.full((1, 3, 3), np.nan), pts[:1])[0]
    assert homography_ok(np.zeros((0, 3, 3)), np.zeros((0, 4, 2))).shape == (0,)


def test_singular_values_of_3x3_match_lapack():
    rng = np.random.default_rng(4)
    for _ in range(500):  # graded matrices too: LAPACK's error is ~ 1e-16 of the largest
        a = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 3, (1, 3))
        sv = np.linalg.svd(a, compute_uv=False)
        hi, lo = homography_kernels.singular_values3(a.copy())
        assert abs(hi - sv[0]) <= 1e-13 * sv[0] and abs(lo - sv[-1]) <= 1e-13 * sv[0]


def test_quad_homographies_equal_opencv_and_reject_degenerate_quads():
    rng = np.random.default_rng(5)
    q0, q1 = _random_quads(rng, 300), _random_quads(rng, 300)
    H, ok = homography_from_quads(q0, q1)
    assert ok.all()
    for a, b, h in zip(q0, q1, H):
        ref = cv2.getPerspectiveTransform(np.float32(a), np.float32(b)).astype(np.float64)
        # both exact on their corners: compare where they send the corners (float32 inputs)
        assert np.abs(project(h, a)[0] - b).max() < 1e-6
        assert np.abs(project(ref, a)[0] - b).max() < 1e-2
    line = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0]])  # collinear corners: singular system
    bad0 = np.stack([line, np.full((4, 2), np.nan), np.zeros((4, 2))])
    _, ok = homography_from_quads(bad0, q1[:3])
    assert not ok.any()


def test_batched_dlt_equals_the_svd_null_vector_of_the_masked_rows():
    rng = np.random.default_rng(6)
    p0 = rng.uniform(0, 800, (40, 30, 2))
    Ht = np.array([[1.1, 0.02, 5], [0.01, 0.9, -3], [1e-4, 2e-5, 1]])
    p1 = project(Ht, p0.reshape(-1, 2))[0].reshape(p0.shape) + rng.normal(0, 0.7, p0.shape)
    mask = rng.random((40, 30)) < 0.6
    mask[0] = False
    mask[1] = np.arange(30) < 3  # fewer than 4 pairs
    p0[2, 4] = np.nan  # a non-finite point counts as masked
    H, ok = fit_homographies(p0, p1, mask)
    assert ok.tolist() == [False, False] + [True] * 38
    for b in range(2, 40):
        m = mask[b] & np.isfinite(p0[b]).all(1)
        ref = _svd_dlt(p0[b, m], p1[b, m])
        assert np.abs(H[b] - ref).max() <= 1e-9 * np.abs(ref).max()


def _svd_dlt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised DLT by the SVD of its rows (the textbook form, no normal equations)."""

    def frame(p):
        c = p.mean(0)
        s = np.sqrt(2) / np.linalg.norm(p - c, axis=1).mean()
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])

    t0, t1 = frame(a), frame(b)
    x0 = np.c_[a, np.ones(len(a))] @ t0.T
    x1 = np.c_[b, np.ones(len(b))] @ t1.T
    rows = []
    for (u, v, w), (x, y, z) in zip(x0, x1):
        rows += [[0, 0, 0, -z * u, -z * v, -z * w, y * u, y * v, y * w]]
        rows += [[z * u, z * v, z * w, 0, 0, 0, -x * u, -x * v, -x * w]]
    h = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)
    H = np.linalg.inv(t1) @ h @ t0
    return H / H[2, 2]


def test_warm_up_compiles_what_the_box_stage_calls():
    # after the warm-up, matching a facade pair adds no specialization: no pair compiles
    box_kernels.warm_up()
    before = {k: len(f.signatures) for k, f in _kernels().items()}
    s = make_facade_pair(3, grid=(3, 4), n_points=50, n_clutter=10)
    out = match_boxes(s["objects0"], s["objects1"])
    assert len(out) >= 1
    assert {k: len(f.signatures) for k, f in _kernels().items()} == before
    assert min(before.values()) == 1 and box_kernels.warm_up() > 0
    # the speed benchmark reports that first call on its own line, with the same seconds
    assert f"first call {box_kernels.warm_up():.2f} s" in speed._first_call_line()


def _kernels() -> dict:
    """The compiled functions the box stage calls directly."""
    return {
        "score_pairs": box_kernels.score_pairs,
        "greedy_pairs": box_kernels.greedy_pairs,
        "top_k_rows": box_kernels.top_k_rows,
        "alone_boxes": box_kernels.alone_boxes,
        "stack_box": box_kernels.stack_box,
        "valid_quads": box_kernels.valid_quads,
        "homographies_ok": homography_kernels.homographies_ok,
        "quad_homographies": homography_kernels.quad_homographies,
        "dlt_normal_equations": homography_kernels.dlt_normal_equations,
    }
