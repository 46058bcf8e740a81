"""The compiled loops of the ECC refinement against numpy on generated data, bit for bit: the
zero-mean Jacobian and the zero-mean samples of a warp (numpy's float32 means)."""

from __future__ import annotations

import numpy as np
import pytest

from ogul_hloc.ogul.verify_kernels import centred_gather, ecc_jacobian


def _numpy_jacobian(gx, gy, idx, tw, th):
    """The reference: ``ecc_align``'s numpy expressions before the kernel."""
    L, c = 0.5 * max(th, tw), np.array([(tw - 1) / 2, (th - 1) / 2])
    gx, gy = gx[idx], gy[idx]
    u = ((idx % tw).astype(np.float32) - np.float32(c[0])) / np.float32(L)
    v = ((idx // tw).astype(np.float32) - np.float32(c[1])) / np.float32(L)
    r = gx * u + gy * v
    G = np.stack([gx * u, gx * v, gx, gy * u, gy * v, gy, -r * u, -r * v]) * np.float32(L)
    return G - G.mean(1, keepdims=True)


@pytest.mark.parametrize("shape", [(17, 23), (64, 48), (150, 211)])
def test_ecc_jacobian_is_numpys(shape):
    th, tw = shape
    rng = np.random.default_rng(th)
    gx = (rng.standard_normal(th * tw) * 10.0 ** rng.uniform(-2, 2, th * tw)).astype(np.float32)
    gy = (rng.standard_normal(th * tw) * 3).astype(np.float32)
    idx = np.flatnonzero(rng.uniform(size=th * tw) < 0.7)
    L, c = 0.5 * max(th, tw), ((tw - 1) / 2, (th - 1) / 2)
    G = ecc_jacobian(gx, gy, idx, tw, c[0], c[1], L)
    ref = _numpy_jacobian(gx, gy, idx, tw, th)
    assert G.dtype == np.float32 and G.shape == (8, len(idx))
    assert np.array_equal(G, ref)
    assert np.abs(G.mean(1)).max() < 1e-3 * np.abs(G).max()  # zero-mean rows


@pytest.mark.parametrize("n", [1, 9, 129, 5000, 70001])
def test_centred_gather_is_numpys_zero_mean_sample(n):
    rng = np.random.default_rng(n)
    src = (rng.uniform(0, 1, 2 * n + 3) ** 3 * 100).astype(np.float32)
    idx = np.sort(rng.choice(len(src), n, replace=False))
    ref = src[idx]
    ref -= ref.mean()
    out = centred_gather(src, idx, np.empty(n, np.float32))
    assert np.array_equal(out, ref)
    # a sequential mean would differ somewhere: the test above can fail
    if n > 5000:
        seq = src[idx] - np.float32(np.cumsum(src[idx], dtype=np.float32)[-1] / n)
        assert not np.array_equal(seq, ref)
