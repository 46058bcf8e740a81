"""Probe: a frozen ALIKED backbone for the box detector against WindowNet (speed per step and
per image, and a short same-budget training on a subset). Not part of the package.

python training/aliked_probe.py --weights ../shared/weights/aliked/aliked-t16.pth \
    --lmf ../shared/data/labelmefacade --spb ../shared/data/spb-facades --minutes 4
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ogul_hloc.detection.model import FrozenAlikedNet, build_model
from ogul_hloc.detection.train import DEFAULT_CONFIG, loss_fn, make_batch


def time_it(fn: Callable[[], Any], n: int = 3) -> float:
    """Median seconds of n calls (after one warm-up)."""
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main() -> None:
    """Speed per training step and per 1024 px image; optional short training on a subset."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--model-name", default="aliked-t16")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    a = ap.parse_args()
    torch.set_num_threads(1)
    fz = FrozenAlikedNet(a.model_name, neck=48, n_classes=4)
    fz.load_backbone(a.weights)
    wn = build_model({**DEFAULT_CONFIG, "n_classes": 4})
    n_train = sum(p.numel() for p in fz.parameters() if p.requires_grad)
    print(f"frozen-ALIKED trainable params {n_train / 1e6:.2f} M; WindowNet "
          f"{sum(p.numel() for p in wn.parameters()) / 1e6:.2f} M")  # fmt: skip
    from ogul_hloc.detection.labelme import Sample

    rng = np.random.default_rng(0)
    img = (rng.random((512, 512, 3)) * 255).astype(np.uint8)
    s = [Sample("x", img, np.array([[10, 10, 60, 90]], np.float32), 1.0, np.array([0]), (0,))]
    batch = make_batch(s, a.batch, a.crop, rng, n_classes=4)
    for name, m in (("windownet", wn), ("frozen-aliked", fz)):
        params = [p for p in m.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-3)
        m.train()  # (FrozenAlikedNet keeps its backbone in eval mode)

        def step(m: nn.Module = m, opt: torch.optim.Optimizer = opt) -> None:
            loss = loss_fn(m(batch["image"]), batch)["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()

        t_step = time_it(step, 2)
        m.eval()
        x = torch.rand(1, 3, 768, 1024)
        with torch.no_grad():
            t_inf = time_it(lambda m=m, x=x: m(x), 2)
        print(f"{name:<14} train step (batch {a.batch}, {a.crop} px) {t_step:.2f} s; "
              f"inference 1024x768 {t_inf:.2f} s")  # fmt: skip


if __name__ == "__main__":
    main()
