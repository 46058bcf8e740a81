"""Compiled (numba) loops of verification and refinement: the orientation correlation at every
shift, the doubled-angle field, the best similarity among a KD-tree's candidates, and the ECC
refinement's Jacobian and zero-mean samples (``refine.ecc_align``).

``shifted_sums`` is ``verify.orientation_scores``'s work per shift in one pass without
temporaries. It gives the float32 sums that numpy gave before, bit for bit: numpy's complex64
product (``z * conj(t)``) rounds its real part as one fused multiply-add, and its float32
``sum`` is a pairwise sum (blocks of 8 partial sums, halves above 128 values), which
``pairwise_sum`` repeats. Compiled once per environment (``cache=True``); ``warm_up`` loads it
where a matcher is built.
"""

from __future__ import annotations

import time

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic

from .guided_kernels import best_two_candidates, gather_entries, inside_dilated

_FIRST_CALL_S: list[float] = []  # seconds of this process's first call (compile or load)


@intrinsic
def fma32(typingctx, a, b, c):  # noqa: ANN001, ANN201 (numba intrinsic: typing context, argument types)
    """a·b + c in float32 with one rounding (LLVM's fma)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202 (LLVM code generation)
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True)
def _block_sum(a: np.ndarray, start: int, n: int) -> np.float32:
    """numpy's float32 sum of at most 128 values a[start : start + n] (8 partial sums)."""
    if n < 8:
        res = np.float32(-0.0)
        for i in range(start, start + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    end = start + n - n % 8
    i = start + 8
    while i < end:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < start + n:
        res += a[i]
        i += 1
    return res


@numba.njit(cache=True)
def pairwise_sum(a: np.ndarray, start: int, n: int) -> np.float32:
    """float32 sum of a[start : start + n] in numpy's pairwise order (``np.sum`` of float32):
    above 128 values, the sum of the two halves (the first a multiple of 8 long). numpy
    recurses; this walks the same tree with a stack (numba's cache cannot load recursion)."""
    if n <= 128:
        return _block_sum(a, start, n)
    f_start = np.empty(64, np.int64)  # frames (start, n, children done); depth <= log2(n)
    f_n = np.empty(64, np.int64)
    f_done = np.empty(64, np.int64)
    vals = np.empty(64, np.float32)
    f_start[0], f_n[0], f_done[0] = start, n, 0
    top, nv = 1, 0
    while top > 0:
        s, m = f_start[top - 1], f_n[top - 1]
        if m <= 128:
            vals[nv] = _block_sum(a, s, m)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        done = f_done[top - 1]
        f_done[top - 1] = done + 1
        if done == 0:
            f_start[top], f_n[top], f_done[top] = s, n2, 0
            top += 1
        elif done == 1:
            f_start[top], f_n[top], f_done[top] = s + n2, m - n2, 0
            top += 1
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@numba.njit(cache=True)
def shifted_sums(
    field1: np.ndarray,
    power1: np.ndarray,
    t: np.ndarray,
    mask: np.ndarray,
    lo_x: int,
    lo_y: int,
    d: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per shift d[k] (S, 2) of the window t (h, w) placed at (lo_x, lo_y) in image 1: the
    float32 sums Re(field1 · conj t) and power1 · mask over the part inside image 1, and
    whether that part is at least 2x2 (else both sums are 0)."""
    h1, w1 = field1.shape
    h, w = t.shape
    n_s = len(d)
    cross = np.zeros(n_s, np.float32)
    power = np.zeros(n_s, np.float32)
    inside = np.zeros(n_s, np.bool_)
    buf_c = np.empty(h * w, np.float32)
    buf_p = np.empty(h * w, np.float32)
    f1, tf = field1.view(np.float32), t.view(np.float32)  # (re, im) interleaved
    for k in range(n_s):
        x0, y0 = lo_x + d[k, 0], lo_y + d[k, 1]
        cx0, cy0 = max(x0, 0), max(y0, 0)
        cx1, cy1 = min(x0 + w, w1), min(y0 + h, h1)
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            continue
        inside[k] = True
        n = cx1 - cx0
        i = 0
        for y in range(cy0, cy1):  # row slices (float32 views of the complex rows)
            zr = f1[y, 2 * cx0 : 2 * cx1]
            tr = tf[y - y0, 2 * (cx0 - x0) : 2 * (cx1 - x0)]
            pr = power1[y, cx0:cx1]
            mr = mask[y - y0, cx0 - x0 : cx1 - x0]
            oc, op = buf_c[i : i + n], buf_p[i : i + n]
            for j in range(n):
                oc[j] = fma32(zr[2 * j], tr[2 * j], zr[2 * j + 1] * tr[2 * j + 1])
                op[j] = pr[j] * mr[j]
            i += n
        cross[k] = pairwise_sum(buf_c, 0, i)
        power[k] = pairwise_sum(buf_p, 0, i)
    return cross, power, inside


@numba.njit(cache=True)
def magnitude(gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m², m): the squared magnitude gx² + gy² and the magnitude of a gradient, float32."""
    h, w = gx.shape
    m2 = np.empty((h, w), np.float32)
    m = np.empty((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            a, b = gx[y, x], gy[y, x]
            m2[y, x] = a * a + b * b
            m[y, x] = np.sqrt(m2[y, x])
    return m2, m


@numba.njit(cache=True)
def saturated(m: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """m / (m + mean + 1e-3), float32 (the locally normalised weight of a magnitude m)."""
    h, w = m.shape
    out = np.empty((h, w), np.float32)
    eps = np.float32(1e-3)
    for y in range(h):
        for x in range(w):
            out[y, x] = m[y, x] / ((m[y, x] + mean[y, x]) + eps)
    return out


@numba.njit(cache=True)
def contrast(m2: np.ndarray, m: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """saturated(m, mean) · (m2 / (m2 + 1e-6)), float32: |doubled_angle| without the field."""
    h, w = m.shape
    out = np.empty((h, w), np.float32)
    eps, eps2 = np.float32(1e-3), np.float32(1e-6)
    for y in range(h):
        for x in range(w):
            s = m[y, x] / ((m[y, x] + mean[y, x]) + eps)
            out[y, x] = s * (m2[y, x] / (m2[y, x] + eps2))
    return out


@numba.njit(cache=True)
def doubled_angle(gx: np.ndarray, gy: np.ndarray, m2: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(H, W) complex64 ((gx² - gy²) + 2i·gx·gy) / (m2 + 1e-6) · w, rounded as numpy's
    complex64 arithmetic rounds it: each part times 1 / (m2 + 1e-6), then times w."""
    h, wd = gx.shape
    out = np.empty((h, wd), np.complex64)
    eps, two, one = np.float32(1e-6), np.float32(2.0), np.float32(1.0)
    for y in range(h):
        for x in range(wd):
            a, b = gx[y, x], gy[y, x]
            r = one / (m2[y, x] + eps)
            re = ((a * a - b * b) * r) * w[y, x]
            im = ((two * (a * b)) * r) * w[y, x]
            out[y, x] = complex(re, im)
    return out


@numba.njit(cache=True)
def best_similarity(sim: np.ndarray, rows: np.ndarray, j: np.ndarray, n1: int) -> np.ndarray:
    """(P,) the largest sim[rows[p], j[p, c]] over the candidates j[p, c] < n1 (a KD-tree's
    misses are n1), -inf where there is none (NaN propagates, as in ``np.max``)."""
    n_p, k = j.shape
    best = np.empty(n_p, sim.dtype)
    for p in range(n_p):
        b = -np.inf
        for c in range(k):
            if j[p, c] < n1:
                v = sim[rows[p], j[p, c]]
                if v > b or v != v:
                    b = v
                if b != b:
                    break
        best[p] = b
    return best


# the ECC refinement (``refine.ecc_align``): the same float32 arrays as its numpy expressions
# gave, the same products in the same order and numpy's float32 means (a pairwise sum divided
# by the count in float64, rounded to float32); its dot products stay numpy's (BLAS)


@numba.njit(cache=True)
def _mean(a: np.ndarray) -> np.float32:
    """np.mean of a float32 vector, as numpy rounds it."""
    return np.float32(np.float64(pairwise_sum(a, 0, len(a))) / np.float64(len(a)))


@numba.njit(cache=True)
def centred_gather(src: np.ndarray, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = src[idx] - mean(src[idx]) (float32; src flat, out as long as idx)."""
    for p in range(len(idx)):
        out[p] = src[idx[p]]
    m = _mean(out)
    for p in range(len(idx)):
        out[p] = out[p] - m
    return out


@numba.njit(cache=True)
def ecc_jacobian(
    gx: np.ndarray, gy: np.ndarray, idx: np.ndarray, width: int, c0: float, c1: float, half: float
) -> np.ndarray:
    """(8, P) float32 zero-mean Jacobian of the template's homography parameters at the pixels
    idx (flat, of rows ``width`` long) of the gradients gx, gy (flat): with u, v the pixel's
    coordinates centred on (c0, c1) and divided by ``half``, and r = gx·u + gy·v, the rows
    gx·u, gx·v, gx, gy·u, gy·v, gy, -r·u, -r·v, each times ``half``, less their means."""
    n = len(idx)
    G = np.empty((8, n), np.float32)
    fc0, fc1, L = np.float32(c0), np.float32(c1), np.float32(half)
    for p in range(n):
        k = idx[p]
        u = (np.float32(k % width) - fc0) / L
        v = (np.float32(k // width) - fc1) / L
        a, b = gx[k], gy[k]
        r = -(a * u + b * v)
        G[0, p] = (a * u) * L
        G[1, p] = (a * v) * L
        G[2, p] = a * L
        G[3, p] = (b * u) * L
        G[4, p] = (b * v) * L
        G[5, p] = b * L
        G[6, p] = (r * u) * L
        G[7, p] = (r * v) * L
    for j in range(8):
        m = _mean(G[j])
        for p in range(n):
            G[j, p] = G[j, p] - m
    return G


def warm_up() -> float:
    """Run the kernels once on a tiny input (compiles them or loads them from the cache); the
    seconds this process's first call took (later calls run nothing)."""
    if not _FIRST_CALL_S:
        t = time.perf_counter()
        f = np.ones((4, 4), np.complex64)
        shifted_sums(f, np.ones((4, 4), np.float32), f, np.ones((4, 4), np.float32), 0, 0,
                     np.zeros((1, 2), np.int64))  # fmt: skip
        doubled_angle(*np.ones((4, 4, 4), np.float32))
        m2, m = magnitude(*np.ones((2, 4, 4), np.float32))
        saturated(m, m)
        contrast(m2, m, m)
        i = np.arange(4)
        centred_gather(np.ones(4, np.float32), i, np.empty(4, np.float32))
        ecc_jacobian(np.ones(4, np.float32), np.ones(4, np.float32), i, 2, 0.5, 0.5, 1.0)
        inside_dilated(np.zeros((1, 2)), np.array([[0.0, 0], [1, 0], [0, 1]]), 1.0)
        one, i1 = np.ones((2, 2), np.float32), np.ones(1, np.int64)
        gather_entries(one, i1 - 1, i1)
        for s in (one, one.T):  # guided matching reads the similarity and its transpose
            best_two_candidates(s, i1, i1, i1[:, None], np.ones((1, 1)), i1 > 0, 1.0, 0.0)
        best_similarity(
            np.ones((2, 2), np.float32), np.zeros(1, np.int64), np.zeros((1, 2), np.int64), 2
        )
        _FIRST_CALL_S.append(time.perf_counter() - t)
    return _FIRST_CALL_S[0]
