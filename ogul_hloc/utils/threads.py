"""One thread count for every pool a process computes with: torch's, OpenCV's and the BLAS
(OpenBLAS / MKL) under numpy and scipy (``threadpoolctl``)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import cv2
import torch
from threadpoolctl import threadpool_limits


def set_threads(n: int) -> None:
    """torch, OpenCV and the loaded BLAS libraries use n threads from now on."""
    torch.set_num_threads(int(n))
    cv2.setNumThreads(int(n))
    threadpool_limits(limits=int(n))


@contextlib.contextmanager
def threads(n: int) -> Iterator[None]:
    """Every pool at n threads inside the block, as before after it."""
    old_t, old_c = torch.get_num_threads(), cv2.getNumThreads()
    with threadpool_limits(limits=int(n)):
        torch.set_num_threads(int(n))
        cv2.setNumThreads(int(n))
        try:
            yield
        finally:
            torch.set_num_threads(old_t)
            cv2.setNumThreads(old_c)
