"""Nearest-neighbour helpers on similarities: top-k, ratio and distance tests, mutual check."""

from __future__ import annotations

import torch

from .nn_kernels import top2_of_blocks


def find_nn(
    sim: torch.Tensor, ratio_thresh: float | None, distance_thresh: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Best match per row of a similarity matrix, with optional ratio and distance tests."""
    n0, n1 = sim.shape
    if n0 == 0 or n1 == 0:
        return -torch.ones(n0, dtype=torch.long, device=sim.device), torch.zeros(
            n0, device=sim.device
        )
    k = 2 if (ratio_thresh is not None and n1 >= 2) else 1
    sim_nn, ind_nn = sim.topk(k, dim=-1, largest=True)
    return select_matches(sim_nn, ind_nn, ratio_thresh, distance_thresh)


def normalize_descriptors(desc: torch.Tensor) -> torch.Tensor:
    """D×N descriptors as float32, L2-normalised per column, NaN (e.g. zero columns) to 0."""
    return torch.nan_to_num(torch.nn.functional.normalize(desc.float(), dim=0))


def mutual_check(m0: torch.Tensor, m1: torch.Tensor) -> torch.Tensor:
    """Keep matches of m0 whose reverse match points back."""
    inds0 = torch.arange(m0.shape[-1], device=m0.device)
    valid = m0 > -1
    back = torch.where(valid, m1.gather(-1, m0.clamp(min=0)), torch.full_like(m0, -1))
    return torch.where(valid & (back == inds0), m0, torch.full_like(m0, -1))


def _compiled(
    device: torch.device, dtype: torch.dtype, shape: tuple[int, ...], grad: bool, k: int = 2
) -> bool:
    """Whether the compiled single-pass top-2 takes a similarity matrix of this device, dtype
    and shape (CPU, float32, k = 2, at least 2 x 2, no autograd); otherwise torch's top-k does."""
    cpu32 = device.type == "cpu" and dtype == torch.float32
    return k == 2 and cpu32 and min(shape) >= 2 and not grad


def _blockwise_top2(
    d0: torch.Tensor, d1: torch.Tensor, block: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-2 similarities/indices per row and per column of d0ᵀd1, in row blocks."""
    n0, n1 = d0.shape[1], d1.shape[1]
    k = min(2, n1)
    kc = min(2, n0)
    if n0 <= block:
        return top2(d0.t() @ d1)
    dev = d0.device
    dtype = torch.promote_types(d0.dtype, d1.dtype)
    if _compiled(dev, dtype, (n0, n1), d0.requires_grad or d1.requires_grad):
        # one compiled pass per block, the columns folded in
        blocks = ((d0[:, s : s + block].t() @ d1).numpy() for s in range(0, n0, block))
        return tuple(torch.from_numpy(a) for a in top2_of_blocks(blocks, n0, n1))
    row_s = torch.empty(n0, k, device=dev)
    row_i = torch.empty(n0, k, dtype=torch.long, device=dev)
    col_s = torch.full((kc, n1), -float("inf"), device=dev)
    col_i = torch.zeros((kc, n1), dtype=torch.long, device=dev)
    for start in range(0, n0, block):
        sim = d0[:, start : start + block].t() @ d1
        s, i = sim.topk(k, dim=1)
        row_s[start : start + block], row_i[start : start + block] = s, i
        cs, ci = sim.topk(min(kc, sim.shape[0]), dim=0)
        cat_s = torch.cat([col_s, cs], 0)
        cat_i = torch.cat([col_i, ci + start], 0)
        top, idx = cat_s.topk(kc, dim=0)
        col_s, col_i = top, cat_i.gather(0, idx)
    return row_s, row_i, col_s.t(), col_i.t()


def top2(sim: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-2 similarities/indices per row and per column of a precomputed similarity matrix."""
    return topk_rows_cols(sim, 2)


def topk_rows_cols(
    sim: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sorted top-k similarities/indices per row (N0, k) and per column (N1, k) of a matrix.

    On the CPU at k = 2 one compiled pass makes both (``nn_kernels``; exact ties: the lower
    index first). Elsewhere the column pass runs on a transposed contiguous copy: a top-k along
    dim 0 of a row-major matrix is 2-2.5x slower than along dim 1 of its transpose.
    """
    n0, n1 = sim.shape
    if _compiled(sim.device, sim.dtype, sim.shape, sim.requires_grad, k):
        return tuple(torch.from_numpy(a) for a in top2_of_blocks([sim.numpy()], n0, n1))
    row_s, row_i = sim.topk(min(k, n1), dim=1)
    col_s, col_i = sim.t().contiguous().topk(min(k, n0), dim=1)
    return row_s, row_i, col_s, col_i


def select_matches(
    sim_nn: torch.Tensor,
    ind_nn: torch.Tensor,
    ratio_thresh: float | None,
    distance_thresh: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Matches and scores from each row's top-1/top-2 (N, k) similarities and indices."""
    n = sim_nn.shape[0]
    dist_nn = (2 * (1 - sim_nn)).clamp(min=0).sqrt()
    mask = torch.ones(n, dtype=torch.bool, device=sim_nn.device)
    if ratio_thresh is not None and sim_nn.shape[1] == 2:
        mask &= dist_nn[:, 0] <= ratio_thresh * dist_nn[:, 1]
    if distance_thresh is not None:
        mask &= dist_nn[:, 0] <= distance_thresh
    matches = torch.where(mask, ind_nn[:, 0], torch.full_like(ind_nn[:, 0], -1))
    scores = torch.where(mask, (sim_nn[:, 0] + 1) / 2, torch.zeros_like(sim_nn[:, 0]))
    return matches, scores


def nn_match(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    ratio_threshold: float | None = None,
    distance_threshold: float | None = None,
    do_mutual_check: bool = True,
    block: int | None = None,
    device: str | torch.device | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Match D×N0 to D×N1 descriptors (L2-normalised here); returns matches0 and scores (N0,).

    Runs on ``device`` (None: where desc0 lies) and returns tensors there. Works in row
    blocks, so memory stays bounded for tens of thousands of keypoints.
    """
    dev = desc0.device if device is None else torch.device(device)
    n0, n1 = desc0.shape[1], desc1.shape[1]
    if n0 == 0 or n1 == 0:
        return -torch.ones(n0, dtype=torch.long, device=dev), torch.zeros(n0, device=dev)
    desc0, desc1 = normalize_descriptors(desc0.to(dev)), normalize_descriptors(desc1.to(dev))
    if block is None:  # keep each similarity block under ~256 MB
        block = max(256, (1 << 26) // max(n1, 1))
    row_s, row_i, col_s, col_i = _blockwise_top2(desc0, desc1, block)
    m0, s0 = select_matches(row_s, row_i, ratio_threshold, distance_threshold)
    if do_mutual_check:
        m1, _ = select_matches(col_s, col_i, ratio_threshold, distance_threshold)
        m0 = mutual_check(m0, m1)
        s0 = torch.where(m0 > -1, s0, torch.zeros_like(s0))
    return m0, s0
