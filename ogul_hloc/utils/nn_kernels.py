"""Compiled (numba) top-2 of a similarity matrix per row and per column in one pass.

Nearest-neighbour matching needs each row's and each column's two best similarities. On the
CPU, ``torch.topk`` along rows plus a transposed copy for the columns reads the matrix three
times and costs 5-10x this single pass. Order: value first, then the lower index (``topk``
leaves exact ties in an unspecified order). The matrix must hold no NaN (the similarity of
``nn.normalize_descriptors`` output never does). Compiled once per environment
(``cache=True``); ``warm_up`` loads it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numba
import numpy as np

_FIRST_CALL_S: list[float] = []


@numba.njit(cache=True, nogil=True)
def top2_pass(
    sim: np.ndarray,
    row_s: np.ndarray,
    row_i: np.ndarray,
    col_s: np.ndarray,
    col_i: np.ndarray,
    offset: int,
) -> None:
    """Write rows' top-2 of sim (R, C) into row_s / row_i (R, 2); fold its rows (numbered from
    ``offset``) into the running column top-2 col_s / col_i (2, C) (index -1: none yet)."""
    n0, n1 = sim.shape
    c1, c2, k1, k2 = col_s[0], col_s[1], col_i[0], col_i[1]
    for i in range(n0):
        row = sim[i]
        b1 = b2 = -np.inf
        j1 = j2 = -1
        for j in range(n1):
            v = row[j]
            if v > b2 or j2 < 0:
                if v > b1 or j1 < 0:
                    b2, j2, b1, j1 = b1, j1, v, j
                else:
                    b2, j2 = v, j
        row_s[i, 0], row_s[i, 1], row_i[i, 0], row_i[i, 1] = b1, b2, j1, j2
        r = i + offset
        for j in range(n1):
            v = row[j]
            if v > c2[j] or k2[j] < 0:
                if v > c1[j] or k1[j] < 0:
                    c2[j], k2[j], c1[j], k1[j] = c1[j], k1[j], v, r
                else:
                    c2[j], k2[j] = v, r


def top2_of_blocks(blocks: Iterable[np.ndarray], n0: int, n1: int) -> tuple[np.ndarray, ...]:
    """(row_s, row_i) (N0, 2) and (col_s, col_i) (N1, 2), each sorted best first, of the
    float32 (N0, N1) matrix given as consecutive row blocks (N0, N1 at least 2)."""
    row_s, row_i = np.empty((n0, 2), np.float32), np.empty((n0, 2), np.int64)
    col_s, col_i = np.full((2, n1), -np.inf, np.float32), np.full((2, n1), -1, np.int64)
    start = 0
    for sim in blocks:
        sim = np.ascontiguousarray(sim, np.float32)
        end = start + len(sim)
        top2_pass(sim, row_s[start:end], row_i[start:end], col_s, col_i, start)
        start = end
    return row_s, row_i, col_s.T.copy(), col_i.T.copy()


def top2_rows_cols(sim: np.ndarray) -> tuple[np.ndarray, ...]:
    """``top2_of_blocks`` of one float32 (N0, N1) matrix."""
    return top2_of_blocks([sim], *sim.shape)


def warm_up() -> float:
    """Run the kernel once on a tiny input (compiles it or loads it from the cache); the
    seconds this process's first call took (later calls run nothing)."""
    if not _FIRST_CALL_S:
        t = time.perf_counter()
        top2_rows_cols(np.eye(3, dtype=np.float32))
        _FIRST_CALL_S.append(time.perf_counter() - t)
    return _FIRST_CALL_S[0]
