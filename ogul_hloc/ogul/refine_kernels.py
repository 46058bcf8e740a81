"""Compiled (numba) loops of the ECC refinement (``refine.ecc_align``): its Jacobian and the
zero-mean samples of each iteration's warp.

Both give the float32 arrays that numpy gave, bit for bit: the same products in the same order,
and means as numpy's float32 ``mean`` makes them (a pairwise sum, ``pairwise_sum``, divided by
the count in float64 and rounded to float32). The dot products stay numpy's (BLAS). Compiled
once per environment (``cache=True``); ``verify_kernels.warm_up`` loads them.
"""

from __future__ import annotations

import numba
import numpy as np

from .verify_kernels import pairwise_sum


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
