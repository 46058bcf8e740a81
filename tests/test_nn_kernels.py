"""The compiled top-2 of a similarity (``utils.nn_kernels``) against torch's top-k."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ogul_hloc.utils import nn
from ogul_hloc.utils.nn_kernels import top2_rows_cols


def _torch_top2(sim: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Rows' and columns' top-2 by torch (the reference where no two entries tie)."""
    rs, ri = sim.topk(2, dim=1)
    cs, ci = sim.t().contiguous().topk(2, dim=1)
    return rs, ri, cs, ci


def _descriptors(rng: np.random.Generator, n: int) -> torch.Tensor:
    """n random 32-d descriptors, L2-normalised (D x N), so no two similarities tie."""
    return nn.normalize_descriptors(torch.from_numpy(rng.standard_normal((32, n), np.float32)))


@pytest.mark.parametrize("shape", [(2, 2), (2, 500), (500, 2), (37, 1001), (1200, 800)])
def test_top2_equals_torch_topk_without_ties(shape):
    rng = np.random.default_rng(sum(shape))
    sim = _descriptors(rng, shape[0]).t() @ _descriptors(rng, shape[1])
    got = nn.topk_rows_cols(sim, 2)
    for a, b in zip(got, _torch_top2(sim)):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)


@pytest.mark.parametrize("block", [1, 7, 256])
def test_blockwise_top2_folds_the_columns_of_every_block(block):
    rng = np.random.default_rng(block)
    d0, d1 = _descriptors(rng, 700), _descriptors(rng, 300)
    # the reference sees the same block products (a block's GEMM may round apart from the full one)
    sim = torch.cat([d0[:, s : s + block].t() @ d1 for s in range(0, 700, block)])
    got = nn._blockwise_top2(d0, d1, block)
    for a, b in zip(got, _torch_top2(sim)):
        assert torch.equal(a, b)


def test_ties_go_to_the_lower_index_and_minus_inf_is_ranked():
    sim = np.array(
        [[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 2.0, 2.0], [-np.inf, -np.inf, -np.inf]],
        np.float32,
    )
    rs, ri, cs, ci = top2_rows_cols(sim)
    assert ri.tolist() == [[0, 1], [0, 1], [1, 2], [0, 1]]
    assert rs[3].tolist() == [-np.inf, -np.inf]
    # columns: column 0 has 1, 1, 0, -inf -> rows 0 and 1; column 1: 2 (row 2), then row 0
    assert ci.tolist() == [[0, 1], [2, 0], [2, 1]]
    assert cs.tolist() == [[1.0, 1.0], [2.0, 1.0], [2.0, 1.0]]
    # one finite entry first in its row: it leads, and the second is the lowest other index
    rs, ri, _, _ = top2_rows_cols(np.array([[5.0, -np.inf, -np.inf], [-np.inf] * 3], np.float32))
    assert ri.tolist() == [[0, 1], [0, 1]] and rs[0].tolist() == [5.0, -np.inf]


def test_mutual_nn_picks_the_lower_index_of_duplicate_keypoints():
    rng = np.random.default_rng(3)
    d0, d1 = rng.standard_normal((16, 6), np.float32), rng.standard_normal((16, 5), np.float32)
    d1[:, 4] = d0[:, 2]  # image 1's feature 4 is image 0's feature 2
    d0[:, 5] = d0[:, 2]  # and image 0 holds feature 2 twice (as duplicate SIFT keypoints do)
    m0, _ = nn.nn_match(torch.from_numpy(d0), torch.from_numpy(d1))
    assert m0[2].item() == 4 and m0[5].item() == -1
