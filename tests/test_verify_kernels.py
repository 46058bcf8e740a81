"""The compiled loops of verification against numpy on generated data, bit for bit: numpy's
float32 pairwise sum, the shifted window sums of the orientation correlation (windows inside,
across the border and outside image 1), and the doubled-angle orientation field."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from ogul_hloc.ogul import verify_kernels
from ogul_hloc.ogul.verify import _gradients, contrast_weight, image_evidence, orientation_field
from ogul_hloc.ogul.verify_kernels import best_similarity, doubled_angle, pairwise_sum, shifted_sums


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 15, 127, 128, 129, 136, 255, 1000, 8193, 50001])
def test_pairwise_sum_is_numpys_float32_sum(n):
    rng = np.random.default_rng(n)
    a = (rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3, n)).astype(np.float32)
    assert pairwise_sum(a, 0, n) == a.sum()
    b = np.concatenate([rng.standard_normal(5).astype(np.float32), a])
    assert pairwise_sum(b, 5, n) == a.sum()  # an offset start


def test_the_summation_order_matters_so_the_test_above_can_fail():
    a = (np.random.default_rng(1).standard_normal(50001) * 1000).astype(np.float32)
    assert np.cumsum(a)[-1] != a.sum()  # numpy's cumsum adds in sequence, sum pairwise


def _numpy_sums(field, t, mask, lo, d):
    """The reference: numpy's window slices and float32 sums (verify's loop before the kernel)."""
    h1, w1 = field.shape
    h, w = t.shape
    out = []
    for dx, dy in d:
        x0, y0 = lo[0] + dx, lo[1] + dy
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x0 + w, w1), min(y0 + h, h1)
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            out.append((0.0, 0.0, False))
            continue
        z = field[cy0:cy1, cx0:cx1]
        tt = t[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        mm = mask[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        out.append(((z * np.conj(tt)).real.sum(), (np.abs(z) ** 2 * mm).sum(), True))
    return [np.array(v) for v in zip(*out)]


def test_shifted_sums_equal_numpys_window_sums_inside_across_and_outside_the_border():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.5)
    img[40:70, 50:90] = 0  # a flat patch: zeros in the field
    field = orientation_field(img)
    win = cv2.GaussianBlur(rng.uniform(0, 255, (37, 53)).astype(np.float32), (0, 0), 1.0)
    mask = np.zeros(win.shape, np.uint8)
    cv2.fillPoly(mask, [np.array([[3, 2], [50, 6], [45, 35], [1, 30]], np.int32)], 1)
    mask = mask.astype(np.float32)
    t = orientation_field(win) * mask
    lo = (60, 40)
    # inside; across the left / bottom border; 1 column inside; outside (too thin or beyond)
    d = np.array([[0, 0], [5, -3], [-75, 0], [0, 70], [-111, 0], [-112, 0], [200, 0], [0, -90]])
    cross, power, inside = shifted_sums(field, np.abs(field) ** 2, t, mask, *lo, d)
    ref_cross, ref_power, ref_inside = _numpy_sums(field, t, mask, lo, d)
    assert inside.tolist() == ref_inside.tolist() == [True] * 5 + [False] * 3
    assert np.array_equal(cross, ref_cross) and np.array_equal(power, ref_power)
    assert cross.dtype == power.dtype == np.float32
    assert power[0] > 0 and abs(cross[0]) > 0


def test_orientation_field_and_contrast_weight_are_numpys_float32_maps():
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (90, 110)).astype(np.float32), (0, 0), 2.0)
    img[20:50, 30:60] = 128  # flat: zero gradient
    g = cv2.GaussianBlur(img, (0, 0), 0.5)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    m2 = gx * gx + gy * gy
    m = np.sqrt(m2)
    mean = cv2.blur(m, (15, 15))
    w = m / (m + mean + 1e-3)
    ref = ((((gx * gx - gy * gy) + 2j * (gx * gy)) / (m2 + 1e-6)) * w).astype(np.complex64)
    parts = _gradients(img, 0.5, 15)
    assert all(np.array_equal(a, b) for a, b in zip(parts, (gx, gy, m2, m, mean)))
    z = orientation_field(img)
    assert z.dtype == np.complex64 and np.array_equal(z, ref)
    assert np.array_equal(doubled_angle(gx, gy, m2, w), ref)
    assert np.array_equal(contrast_weight(img), w * (m2 / (m2 + 1e-6)))
    # a ramp along (cos 30°, sin 30°): the doubled angle is 60° wherever the gradient is defined
    yy, xx = np.mgrid[0:40, 0:40].astype(np.float32)
    ramp = 3 * (np.cos(np.pi / 6) * xx + np.sin(np.pi / 6) * yy)
    z = orientation_field(ramp)[5:-5, 5:-5]
    assert np.allclose(np.angle(z), np.pi / 3, atol=1e-4)


def test_image_evidence_holds_the_power_map_and_counts_its_bytes():
    img = np.random.default_rng(3).uniform(0, 255, (60, 80)).astype(np.uint8)
    ev = image_evidence(img, 0.5)
    assert ev.power.dtype == np.float32 and np.array_equal(ev.power, np.abs(ev.field) ** 2)
    sizes = ev.gray.nbytes + ev.field.nbytes + ev.full.nbytes + ev.power.nbytes
    assert ev.nbytes == sizes == 30 * 40 * (4 + 8 + 4) + 60 * 80


def test_warm_up_reports_the_first_call_once():
    from ogul_hloc.benchmarks import speed

    first = verify_kernels.warm_up()
    assert first >= 0 and verify_kernels.warm_up() == first
    assert f"verification kernels {first:.2f} s" in speed._first_call_line()


def test_best_similarity_is_the_max_over_a_kd_trees_candidates():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    kp1 = rng.uniform(0, 50, (300, 2))
    sim = rng.standard_normal((40, 300)).astype(np.float32)
    pts, rows = rng.uniform(-20, 70, (500, 2)), rng.integers(0, 40, 500)
    _, j = cKDTree(kp1).query(pts, k=8, distance_upper_bound=3.0)
    valid = j < len(kp1)
    ref = np.where(valid, sim[rows[:, None], np.where(valid, j, 0)], -np.inf).max(1)
    best = best_similarity(sim, rows, j, len(kp1))
    assert best.dtype == np.float32 and np.array_equal(best, ref)
    assert 0 < valid.any(1).sum() < len(pts) and np.isneginf(best[~valid.any(1)]).all()
    p = np.nonzero(valid.sum(1) >= 2)[0][0]
    sim[rows[p], j[p, 1]] = np.nan  # NaN propagates as in np.max
    assert np.isnan(best_similarity(sim, rows, j, len(kp1))[p])


def test_median_is_numpys_median_of_finite_values():
    from ogul_hloc.ogul.verify import _median

    rng = np.random.default_rng(5)
    for n in range(1, 30):
        x = rng.standard_normal((n, 2)) * 10.0 ** rng.uniform(-3, 3)
        assert np.array_equal(_median(x), np.median(x, axis=0))
        assert _median(x[:, 0]) == np.median(x[:, 0])
    assert np.isnan(_median(np.zeros((0, 2)))).all()


def test_keypoint_tree_is_reused_for_equal_points_only():
    from ogul_hloc.ogul.guided import keypoint_tree

    kp = np.random.default_rng(6).uniform(0, 100, (50, 2))
    kp[3] = np.nan
    p, tree = keypoint_tree(kp)
    assert np.array_equal(p[3], [1e12, 1e12]) and np.array_equal(tree.data, p)
    assert keypoint_tree(kp.copy())[1] is tree  # equal points, another array
    moved = kp.copy()
    moved[0, 0] += 1
    p2, tree2 = keypoint_tree(moved)
    assert tree2 is not tree and np.array_equal(tree2.data[0], moved[0])
    assert keypoint_tree(kp)[1] is tree  # an earlier image's tree is still kept
    for k in range(10):  # up to _MAX_TREES of them
        keypoint_tree(kp + k + 1)
    assert keypoint_tree(kp)[1] is not tree


def test_in_support_equals_the_numpy_edge_distances_on_and_near_the_border():
    from ogul_hloc.geometry.quads import polygon_area
    from ogul_hloc.ogul.guided import convex_hull, in_support

    rng = np.random.default_rng(7)
    for _ in range(20):
        hull = convex_hull(rng.uniform(0, 100, (8, 2)))
        e = np.roll(hull, -1, axis=0) - hull
        area_margin = 0.1 * np.sqrt(polygon_area(hull)) + 2.0
        # points on the dilated edges (rounding decides), near them and anywhere
        t = rng.uniform(0, 1, (200, 1))
        nrm = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1)[:, None]
        k = rng.integers(0, len(hull), 200)
        on = hull[k] + t * e[k] + area_margin * nrm[k]
        pts = np.concatenate(
            [on, on + rng.normal(0, 1e-9, on.shape), rng.uniform(-20, 120, (300, 2))]
        )
        cross = e[None, :, 0] * (pts[:, None, 1] - hull[None, :, 1]) - e[None, :, 1] * (
            pts[:, None, 0] - hull[None, :, 0]
        )
        ref = (cross / np.maximum(np.linalg.norm(e, axis=1), 1e-12)[None] >= -area_margin).all(1)
        got = in_support(pts, hull, 0.1, 2.0)
        assert np.array_equal(got, ref) and 0 < got.sum() < len(pts)
    assert not in_support(np.array([[np.nan, 0.0]]), hull, 0.1, 2.0)[0]


def test_gather_entries_is_the_indexed_sub_matrix():
    from ogul_hloc.ogul.guided import _gather
    from ogul_hloc.ogul.guided_kernels import gather_entries

    rng = np.random.default_rng(4)
    sim = rng.standard_normal((50, 70)).astype(np.float32)
    rows, cols = rng.choice(50, 13, replace=False), np.sort(rng.choice(70, 40, replace=False))
    assert np.array_equal(gather_entries(sim, rows, cols), sim[rows][:, cols])
    assert np.array_equal(gather_entries(sim.T, cols, rows), sim.T[cols][:, rows])  # strided
    assert gather_entries(sim, rows[:0], cols).shape == (0, 40)
    t = _gather(torch.from_numpy(sim), torch.from_numpy(rows), torch.from_numpy(cols))
    assert t.dtype == torch.float32 and np.array_equal(t.numpy(), sim[rows][:, cols])


def test_best_two_candidates_ranks_like_a_sort_and_the_nearest_wins_a_tie():
    from ogul_hloc.ogul.guided_kernels import best_two_candidates

    rng = np.random.default_rng(7)
    sim = rng.integers(0, 6, (30, 40)).astype(np.float32) / 5  # many exact ties
    n_p, k = 200, 8
    rows, cand = rng.integers(0, 30, n_p), rng.integers(0, 41, (n_p, k))  # 40: no neighbour
    dist = np.sort(rng.uniform(0, 10, (n_p, k)), 1)
    allowed = rng.uniform(size=40) < 0.7
    cols = rng.permutation(40)
    for w in (0.0, 0.3):
        j, best, second = best_two_candidates(sim, rows, cols, cand, dist, allowed, 10.0, w)
        assert best.dtype == np.float32
        for p in range(n_p):
            ok = [c for c in range(k) if cand[p, c] < 40 and allowed[cand[p, c]]]
            s = [float(sim[rows[p], cols[cand[p, c]]]) for c in ok]
            r = [v - w * (dist[p, c] / 10) ** 2 for v, c in zip(s, ok)]
            if not ok:
                assert j[p] == 0 and best[p] == second[p] == -np.inf
                continue
            order = sorted(range(len(ok)), key=lambda a: (-r[a], a))  # stable: nearest first
            assert j[p] == cand[p, ok[order[0]]] and best[p] == np.float32(s[order[0]])
            assert second[p] == (np.float32(s[order[1]]) if len(ok) > 1 else -np.inf)
    # on the transpose it reads sim[cols[q], rows[p]] (guided matching's mutual check)
    r, c = rows % 30, cand % 30
    j, best, _ = best_two_candidates(sim.T, r, np.arange(30), c, dist, np.ones(30, bool), 10.0, 0.0)
    assert np.array_equal(best, sim[c, r[:, None]].max(1))
    assert np.array_equal(j, c[np.arange(n_p), sim[c, r[:, None]].argmax(1)])
