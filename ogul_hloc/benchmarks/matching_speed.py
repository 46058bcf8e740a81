"""NN matcher time per pair against kornia's match_smnn at 2k/4k/8k features (same run)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from ..utils.nn import nn_match


def _time(fn: Callable[[], tuple[torch.Tensor, torch.Tensor]], repeats: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def run(
    sizes: tuple[int, ...] = (2048, 4096, 8192), dim: int = 128, repeats: int = 3, threads: int = 1
) -> list[dict]:
    """Time ours (mutual + ratio 0.8) against kornia.feature.match_smnn (th 0.8) per size."""
    from kornia.feature import match_smnn

    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    rows = []
    for n in sizes:
        d0 = torch.nn.functional.normalize(torch.randn(n, dim, generator=g), dim=1)
        d1 = torch.nn.functional.normalize(
            d0 + 0.5 / dim**0.5 * torch.randn(n, dim, generator=g), dim=1
        )
        ours = _time(lambda d0=d0, d1=d1: nn_match(d0.t(), d1.t(), ratio_threshold=0.8), repeats)
        kor = _time(lambda d0=d0, d1=d1: match_smnn(d0, d1, 0.8), repeats)
        m, _ = nn_match(d0.t(), d1.t(), ratio_threshold=0.8)
        _, idx = match_smnn(d0, d1, 0.8)
        rows.append(
            {
                "num_features": n,
                "ours_s": ours,
                "kornia_smnn_s": kor,
                "ratio": ours / kor,
                "ours_matches": int((m > -1).sum()),
                "kornia_matches": int(len(idx)),
            }
        )
    return rows


def cli(argv: list[str] | None = None) -> list[dict]:
    """Print the table."""
    p = argparse.ArgumentParser(prog="ogul benchmark matching-speed", description=__doc__)
    p.add_argument("--sizes", default="2048,4096,8192")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    rows = run(tuple(int(s) for s in a.sizes.split(",")), repeats=a.repeats, threads=a.threads)
    print(f"{'features':>8} {'ours (s)':>9} {'kornia smnn (s)':>16} {'ratio':>6} {'matches':>15}")
    for r in rows:
        print(
            f"{r['num_features']:>8} {r['ours_s']:9.4f} {r['kornia_smnn_s']:16.4f} "
            f"{r['ratio']:6.2f} {r['ours_matches']:>7}/{r['kornia_matches']:<7}"
        )
    return rows
