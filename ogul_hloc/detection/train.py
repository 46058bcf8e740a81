"""Train WindowNet on LabelMeFacade (CPU, time-budgeted, checkpointing periodically).

python -m ogul_hloc.detection.train --data ../shared/data/labelmefacade \
    --out ogul_hloc/weights/windownet.pt --minutes 65 --threads 1
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .. import logger
from .labelme import Sample, load_samples, load_split
from .model import STRIDE, build_model

DEFAULT_CONFIG = {"widths": [16, 32, 80, 160, 224], "blocks": [0, 1, 2, 3, 2], "neck": 48}


# ----------------------------------------------------------------------------- augmentation
def night_augment(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Imitate night on a float RGB image in [0,1]: lit windows, exposure/gamma drop, tint,
    street-lamp glow and sensor noise. Returns a new float32 image."""
    h, w = img.shape[:2]
    luma = img.mean(axis=2, keepdims=True)
    # exposure and gamma drop
    gamma = rng.uniform(1.2, 2.4)
    expo = math.exp(rng.uniform(math.log(0.06), math.log(0.5)))
    out = np.power(np.clip(img, 0, 1), gamma) * expo
    # colour temperature of the ambient light (sodium orange .. cold blue)
    t = rng.uniform(-1.0, 1.0)
    tint = (
        np.array([1.0 + 0.25 * t, 1.0, 1.0 - 0.35 * t], np.float32)
        if t > 0
        else np.array([1.0 + 0.25 * t, 1.0 + 0.05 * t, 1.0 - 0.2 * t], np.float32)
    )
    out = out * tint
    # randomly lit windows: warm light inside a random subset of the GT boxes
    if len(boxes):
        lit = rng.random(len(boxes)) < rng.uniform(0.1, 0.7)
        for b in boxes[lit]:
            x0, y0 = max(int(b[0] + 0.5), 0), max(int(b[1] + 0.5), 0)
            x1, y1 = min(int(b[2] + 0.5) + 1, w), min(int(b[3] + 0.5) + 1, h)
            if x1 <= x0 or y1 <= y0:
                continue
            warm = np.array([1.0, rng.uniform(0.65, 0.9), rng.uniform(0.3, 0.6)], np.float32)
            inten = rng.uniform(0.4, 1.0)
            patch = luma[y0:y1, x0:x1]
            out[y0:y1, x0:x1] = np.maximum(out[y0:y1, x0:x1], inten * warm * (0.6 + 0.4 * patch))
    # street-lamp glow
    if rng.random() < 0.5:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        r = rng.uniform(0.2, 0.8) * max(h, w)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        glow = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None]
        out = out + glow * rng.uniform(0.05, 0.3) * np.array([1.0, 0.75, 0.4], np.float32)
    # sensor noise (read + shot noise) and mild blur
    sigma = rng.uniform(0.003, 0.04)
    out = out + rng.normal(0, 1, out.shape).astype(np.float32) * (
        sigma + 0.05 * np.sqrt(np.clip(out, 0, 1))
    ) * rng.uniform(0.2, 1.0)
    if rng.random() < 0.3:
        out = cv2.GaussianBlur(out, (3, 3), 0)
    return np.clip(out, 0, 1).astype(np.float32)


def day_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness / contrast / saturation jitter on a float RGB image."""
    b = rng.uniform(0.7, 1.3)
    c = rng.uniform(0.7, 1.3)
    s = rng.uniform(0.6, 1.4)
    g = img.mean(axis=2, keepdims=True)
    img = g + (img - g) * s
    m = img.mean()
    img = (img - m) * c + m
    return np.clip(img * b, 0, 1).astype(np.float32)


def random_crop(
    sample: Sample, crop: int, rng: np.random.Generator, scale_range=(0.55, 2.2)
) -> tuple[np.ndarray, np.ndarray]:
    """Random scaled crop (crop x crop) with flip; returns float image [0,1] and boxes."""
    img, boxes = sample.image, sample.boxes
    h, w = img.shape[:2]
    s = math.exp(rng.uniform(math.log(scale_range[0]), math.log(scale_range[1])))
    sw, sh = w * s, h * s
    # choose top-left of the crop in the scaled image (allow slight padding)
    ox = rng.uniform(min(0.0, sw - crop), max(0.0, sw - crop))
    oy = rng.uniform(min(0.0, sh - crop), max(0.0, sh - crop))
    flip = rng.random() < 0.5
    # map: x' = s*(x+0.5) - 0.5 - ox  (pixel-centre convention)
    a = s
    tx = 0.5 * s - 0.5 - ox
    ty = 0.5 * s - 0.5 - oy
    if flip:
        M = np.array([[-a, 0, crop - 1 - tx], [0, a, ty]], np.float32)
    else:
        M = np.array([[a, 0, tx], [0, a, ty]], np.float32)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.warpAffine(img, M, (crop, crop), flags=interp, borderMode=cv2.BORDER_CONSTANT)
    out = out.astype(np.float32) / 255.0
    if len(boxes):
        b = boxes.copy()
        x0 = (b[:, 0] + 0.5) * s - 0.5 - ox
        x1 = (b[:, 2] + 0.5) * s - 0.5 - ox
        y0 = (b[:, 1] + 0.5) * s - 0.5 - oy
        y1 = (b[:, 3] + 0.5) * s - 0.5 - oy
        if flip:
            x0, x1 = crop - 1 - x1, crop - 1 - x0
        nb = np.stack([x0, y0, x1, y1], 1)
        area = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        cb = np.clip(nb, -0.5, crop - 0.5)
        carea = np.clip(cb[:, 2] - cb[:, 0], 0, None) * np.clip(cb[:, 3] - cb[:, 1], 0, None)
        keep = (carea >= 0.5 * area) & ((cb[:, 2] - cb[:, 0]) >= 2) & ((cb[:, 3] - cb[:, 1]) >= 2)
        nb = cb[keep]
    else:
        nb = np.zeros((0, 4), np.float32)
    return out, nb.astype(np.float32)


# ----------------------------------------------------------------------------- targets
def make_targets(boxes: np.ndarray, size: int, alpha: float = 0.54) -> dict[str, np.ndarray]:
    """CenterNet/TTF targets on a (size/4)^2 grid: heat (elliptic Gaussians, 1 at centres),
    regression targets (log w, log h, dx, dy) and weights in each box's Gaussian core."""
    g = size // STRIDE
    heat = np.zeros((g, g), np.float32)
    reg = np.zeros((4, g, g), np.float32)
    wgt = np.zeros((g, g), np.float32)
    if len(boxes) == 0:
        return {"heat": heat, "reg": reg, "wgt": wgt}
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2
    bw = (boxes[:, 2] - boxes[:, 0]) / STRIDE
    bh = (boxes[:, 3] - boxes[:, 1]) / STRIDE
    u = (cx + 0.5) / STRIDE - 0.5
    v = (cy + 0.5) / STRIDE - 0.5
    iu = np.clip(np.floor(u + 0.5), 0, g - 1)
    iv = np.clip(np.floor(v + 0.5), 0, g - 1)
    sx = np.maximum(alpha * bw / 6, 0.4)
    sy = np.maximum(alpha * bh / 6, 0.4)
    X = np.arange(g, dtype=np.float32)
    ex = np.exp(-((X[None, :] - iu[:, None]) ** 2) / (2 * sx[:, None] ** 2))  # (K, g)
    ey = np.exp(-((X[None, :] - iv[:, None]) ** 2) / (2 * sy[:, None] ** 2))
    hk = ey[:, :, None] * ex[:, None, :]  # (K, g, g)
    heat = hk.max(0)
    arg = hk.argmax(0)
    # centre cells hold exactly 1 (positives of the focal loss)
    heat[iv.astype(int), iu.astype(int)] = 1.0
    core = heat > 0.3
    reg[0] = np.log(np.maximum(bw, 0.25))[arg]
    reg[1] = np.log(np.maximum(bh, 0.25))[arg]
    reg[2] = u[arg] - X[None, :]
    reg[3] = v[arg] - X[:, None]
    wgt = np.where(core, heat, 0.0).astype(np.float32)
    return {"heat": heat, "reg": reg, "wgt": wgt}


def make_batch(
    samples: list[Sample], batch: int, crop: int, rng: np.random.Generator, p_night: float = 0.5
) -> dict[str, torch.Tensor]:
    """Sample a training batch of augmented crops with their targets."""
    imgs, heats, regs, wgts = [], [], [], []
    for _ in range(batch):
        s = samples[rng.integers(len(samples))]
        img, boxes = random_crop(s, crop, rng)
        if rng.random() < p_night:
            img = night_augment(img, boxes, rng)
        else:
            img = day_jitter(img, rng)
        t = make_targets(boxes, crop)
        imgs.append(img.transpose(2, 0, 1))
        heats.append(t["heat"])
        regs.append(t["reg"])
        wgts.append(t["wgt"])
    return {
        "image": torch.from_numpy(np.stack(imgs)),
        "heat": torch.from_numpy(np.stack(heats))[:, None],
        "reg": torch.from_numpy(np.stack(regs)),
        "wgt": torch.from_numpy(np.stack(wgts))[:, None],
    }


def loss_fn(out: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Penalty-reduced focal loss on the heatmap + weighted L1 on size and offset."""
    logit = out[:, :1]
    gt = batch["heat"]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = (gt >= 1.0).float()
    npos = pos.sum().clamp(min=1.0)
    lpos = -(F.logsigmoid(logit)) * (1 - p) ** 2 * pos
    lneg = -(F.logsigmoid(-logit)) * p**2 * (1 - gt) ** 4 * (1 - pos)
    heat_loss = (lpos.sum() + lneg.sum()) / npos
    w = batch["wgt"]
    wsum = w.sum().clamp(min=1e-3)
    reg = batch["reg"]
    size_loss = ((out[:, 1:3] - reg[:, 0:2]).abs() * w).sum() / wsum
    off_loss = ((out[:, 3:5] - reg[:, 2:4]).abs().clamp(max=3.0) * w).sum() / wsum
    total = heat_loss + size_loss + off_loss
    return {"total": total, "heat": heat_loss, "size": size_loss, "offset": off_loss}


# ----------------------------------------------------------------------------- checkpoint
def save_checkpoint(path: Path, model: torch.nn.Module, meta: dict) -> None:
    """Save an fp16 state_dict + config + meta atomically (temp file + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {
        k: (v.half() if v.is_floating_point() else v).clone() for k, v in model.state_dict().items()
    }
    ckpt = {"state_dict": sd, "config": model.config, "meta": meta}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


class EMA:
    """Exponential moving average of a model's parameters and buffers."""

    def __init__(self, model: torch.nn.Module, decay: float = 0.998):
        self.model = copy.deepcopy(model).eval()
        self.decay = decay
        self.n = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Blend the current weights into the average (warm-up on the decay)."""
        self.n += 1
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for e, m in zip(self.model.state_dict().values(), model.state_dict().values()):
            if e.is_floating_point():
                e.mul_(d).add_(m.detach(), alpha=1 - d)
            else:
                e.copy_(m)


# ----------------------------------------------------------------------------- training
def initial_model(
    init: Path | None, config: dict | None, meta_extra: dict | None
) -> tuple[torch.nn.Module, dict]:
    """A fresh WindowNet, or the weights of an earlier checkpoint (recorded in the meta)."""
    if init is None:
        return build_model(config or DEFAULT_CONFIG), dict(meta_extra or {})
    ckpt = torch.load(init, map_location="cpu", weights_only=False)
    model = build_model(ckpt.get("config"))
    model.load_state_dict({k: v.float() for k, v in ckpt["state_dict"].items()})
    prev = ckpt.get("meta", {})
    logger.info("Continuing from %s (%s steps)", init, prev.get("steps"))
    extra = {"init": str(init), "init_steps": prev.get("steps")}
    return model, {**(meta_extra or {}), **extra, "init_elapsed_s": prev.get("elapsed_s")}


def learning_rate(lr: float, step: int, frac: float, warmup: int = 100) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 2% at ``frac`` = 1."""
    return lr * min(1.0, (step + 1) / warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))


def train_step(
    model: torch.nn.Module, opt: torch.optim.Optimizer, ema: EMA, batch: dict
) -> dict[str, float]:
    """One optimiser step on a batch (gradient clipped at 10); the EMA follows. Losses."""
    losses = loss_fn(model(batch["image"]), batch)
    opt.zero_grad(set_to_none=True)
    losses["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    ema.update(model)
    return {k: float(v.detach()) for k, v in losses.items()}


def train(
    samples: list[Sample],
    out: Path,
    minutes: float = 65.0,
    max_steps: int | None = None,
    batch: int = 16,
    crop: int = 256,
    lr: float = 2e-3,
    seed: int = 0,
    ckpt_minutes: float = 3.0,
    config: dict | None = None,
    log_every: int = 20,
    meta_extra: dict | None = None,
    init: Path | None = None,
) -> dict:
    """Train for `minutes` wall clock (or `max_steps`), checkpointing EMA weights to `out`.

    With ``init``, training continues from the weights of an earlier checkpoint.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model, meta_extra = initial_model(init, config, meta_extra)
    nparam = sum(p.numel() for p in model.parameters())
    logger.info("WindowNet %s, %.2f M params", model.config, nparam / 1e6)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    ema = EMA(model)
    budget = minutes * 60.0
    t0 = last_ckpt = time.time()
    history: list[list[float]] = []
    step, run_loss = 0, None

    def meta(done: bool) -> dict:
        return {
            "steps": step,
            "elapsed_s": round(time.time() - t0, 1),
            "batch": batch,
            "crop": crop,
            "lr": lr,
            "seed": seed,
            "params": nparam,
            "final": done,
            "loss_history": history[-200:],
            "licence": "Trained on LabelMeFacade: non-commercial research use only.",
            **meta_extra,
        }

    model.train()
    while (step < max_steps) if max_steps is not None else (time.time() - t0 < budget):
        elapsed = time.time() - t0
        frac = min(step / max_steps, 1.0) if max_steps else min(elapsed / budget, 1.0)
        cur_lr = learning_rate(lr, step, frac)
        for gparam in opt.param_groups:
            gparam["lr"] = cur_lr
        losses = train_step(model, opt, ema, make_batch(samples, batch, crop, rng))
        step += 1
        lv = losses["total"]
        run_loss = lv if run_loss is None else 0.95 * run_loss + 0.05 * lv
        if step % log_every == 0:
            history.append([step, round(time.time() - t0, 1), round(run_loss, 4)])
            logger.info(
                "step %d  %.1f min  lr %.2e  loss %.3f (heat %.3f size %.3f off %.3f)  avg %.3f",
                step, (time.time() - t0) / 60, cur_lr, lv, losses["heat"], losses["size"],
                losses["offset"], run_loss,
            )  # fmt: skip
        if time.time() - last_ckpt >= ckpt_minutes * 60:
            save_checkpoint(out, ema.model, meta(False))
            last_ckpt = time.time()
            logger.info("checkpoint -> %s (step %d)", out, step)
    save_checkpoint(out, ema.model, meta(True))
    logger.info("final checkpoint -> %s (%d steps, %.1f min)", out, step, (time.time() - t0) / 60)
    return {"steps": step, "elapsed_s": time.time() - t0, "history": history}


def calibrate(
    weights: Path,
    data: Path,
    names: list[str],
    out_json: Path | None = None,
    beta: float = 4.0,
    flip_scales: tuple[float, ...] = (),
) -> dict:
    """Evaluate on validation names, choose the recall-favouring operating threshold (max
    F_beta at IoU 0.5, ×1+×2; beta 4 as labels are incomplete) and store it in the checkpoint.

    The checkpoint's inference mode mirrors the image at ``flip_scales`` (default none: the
    plain mode, as shipped); with flip scales the plain mode is calibrated too, so a conf that
    turns mirroring off gets its own threshold.
    """
    from .detector import WindowDetector, detect, inference_mode
    from .evaluate import choose_threshold, evaluate_detections, split_labelme_day_night
    from .labelme import label_path, read_label_boxes, read_rgb

    gts = {n: read_label_boxes(label_path(data, n)) for n in names}
    images = {n: read_rgb(Path(data) / "images" / n) for n in names}
    modes = [tuple(flip_scales)] + ([()] if flip_scales else [])
    results = {}
    for flips in modes:
        det = WindowDetector.from_file(weights, flip_scales=flips)
        preds = {}
        t_total = 0.0
        for n in names:
            t = time.time()
            preds[n] = detect(images[n], det, scales=(1.0, 2.0), score_threshold=0.02)
            t_total += time.time() - t
        thr = choose_threshold(preds, gts, beta=beta)
        res = {"score_threshold": thr, "beta": beta}
        res["time_per_image_s"] = t_total / max(len(names), 1)
        res["flip_scales"] = list(det.flip_scales)
        for part, sub in split_labelme_day_night(list(names)).items():
            if not sub:
                continue
            r = evaluate_detections({k: preds[k] for k in sub}, {k: gts[k] for k in sub}, thr)
            res[part] = {"ap50": r["ap50"], "recall50": r["recall50"], "n_images": len(sub),
                         "n_gt": r["n_gt"], "recall_all": r["recall_all"]}  # fmt: skip
        results[inference_mode(flips)] = res
    res = {**results[inference_mode(modes[0])], "modes": results}
    ckpt = torch.load(weights, map_location="cpu", weights_only=False)
    ckpt["score_threshold"] = res["score_threshold"]
    ckpt["flip_scales"] = list(modes[0])
    ckpt["score_thresholds"] = {k: r["score_threshold"] for k, r in results.items()}
    ckpt["meta"]["validation"] = res
    tmp = Path(str(weights) + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, weights)
    if out_json:
        Path(out_json).write_text(json.dumps(res, indent=1))
    logger.info("calibration: %s", json.dumps(res))
    return res


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="LabelMeFacade root")
    ap.add_argument("--out", type=Path, required=True, help="output checkpoint (.pt)")
    ap.add_argument("--minutes", type=float, default=65.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--steps", type=int, default=None, help="stop after N steps (overrides minutes)"
    )
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt-minutes", type=float, default=3.0)
    ap.add_argument("--max-images", type=int, default=None, help="train on the first N only")
    ap.add_argument("--split", type=Path, default=None, help="split JSON (default: committed)")
    ap.add_argument("--no-calibrate", action="store_true")
    ap.add_argument("--calibrate-only", action="store_true")
    ap.add_argument("--beta", type=float, default=4.0, help="F_beta for the operating threshold")
    ap.add_argument("--init", type=Path, default=None, help="continue from this checkpoint")
    ap.add_argument(
        "--flip-scales",
        default="",
        help="scales at which the mirrored image is averaged in at inference (comma list; "
        "default none, the shipped plain mode)",
    )
    args = ap.parse_args(argv)
    flips = tuple(float(f) for f in args.flip_scales.split(",") if f.strip())
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    split = load_split(args.split) if args.split else load_split()
    if not args.calibrate_only:
        names = split["train"][: args.max_images] if args.max_images else split["train"]
        samples = load_samples(args.data, names, max_side=640)
        train(
            samples, args.out, minutes=args.minutes, max_steps=args.steps, batch=args.batch,
            crop=args.crop, lr=args.lr, seed=args.seed, ckpt_minutes=args.ckpt_minutes,
            meta_extra={"n_train_images": len(names), "threads": args.threads}, init=args.init,
        )  # fmt: skip
    if not args.no_calibrate:
        out_json = args.out.with_suffix(".val.json")
        calibrate(args.out, args.data, split["val"], out_json, args.beta, flips)


if __name__ == "__main__":
    main()
