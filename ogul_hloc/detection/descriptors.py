"""Box descriptors: GeM (or average) pooling of a dense descriptor map over perspective quads.

A quad (TL, TR, BR, BL) is sampled on a canonical ``grid × grid`` lattice through the homography
that maps the unit square onto it, so the descriptor of a window seen under perspective equals
the descriptor of the same window warped to a rectangle. Backbones produce a dense map
``(1, D, h, w)`` at any resolution; sampling uses normalised image coordinates, so the map
resolution does not need to match the image.

GeM is signed for maps with negative values (GeM of the positive part minus GeM of the negative
part): the usual GeM on non-negative maps, and exactly average pooling at p = 1 on any map.

Backbones: ``aliked`` (kornia ALIKED's dense map; weights as in ``utils.weights``), ``d2net``
(VGG16 up to conv4_3 as in D2-Net, local checkpoint), ``raw`` (weight-free oriented-gradient
+ colour maps).
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import logger
from ..geometry.quads import quad_areas
from ..utils.device import resolve_device
from ..utils.image import as_rgb, resize_max
from ..utils.weights import WEIGHTS_DIR_ENV, load_aliked, weights_file

BACKBONES = ("aliked", "d2net", "raw")
POOLINGS = ("gem", "avg")


# --------------------------------------------------------------------------------------------
# Quad geometry
# --------------------------------------------------------------------------------------------


def square_to_quad_homographies(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homographies (M,3,3) from the unit square (0,0),(1,0),(1,1),(0,1) to each quad; ok mask."""
    q = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    x, y = q[..., 0], q[..., 1]
    x0, x1, x2, x3 = x.T
    y0, y1, y2, y3 = y.T
    sx, sy = x0 - x1 + x2 - x3, y0 - y1 + y2 - y3
    dx1, dx2, dy1, dy2 = x1 - x2, x3 - x2, y1 - y2, y3 - y2
    den = dx1 * dy2 - dx2 * dy1
    safe = np.where(np.abs(den) > 1e-12, den, 1.0)
    g = (sx * dy2 - dx2 * sy) / safe
    h = (dx1 * sy - sx * dy1) / safe
    H = np.zeros((len(q), 3, 3))
    H[:, 0] = np.stack([x1 - x0 + g * x1, x3 - x0 + h * x3, x0], -1)
    H[:, 1] = np.stack([y1 - y0 + g * y1, y3 - y0 + h * y3, y0], -1)
    H[:, 2] = np.stack([g, h, np.ones_like(g)], -1)
    area = quad_areas(q)
    ok = np.isfinite(q).all((1, 2)) & (np.abs(den) > 1e-12) & (area > 1e-3)
    ok &= np.isfinite(H).all((1, 2))
    # Keep the orientation-preserving map convex: all grid points must have a positive w.
    corners = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float64)
    w = np.einsum("mij,kj->mki", H, corners)[..., 2]
    ok &= (w > 1e-9).all(1)
    H[~ok] = np.eye(3)
    return H, ok


def quad_sample_points(quads: np.ndarray, grid: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Image points (M, grid*grid, 2) at cell centres of the unit square mapped into each quad."""
    H, ok = square_to_quad_homographies(quads)
    t = (np.arange(grid) + 0.5) / grid
    u, v = np.meshgrid(t, t, indexing="xy")
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(grid * grid)], -1)
    p = np.einsum("mij,kj->mki", H, uv1)
    pts = p[..., :2] / p[..., 2:3]
    return pts, ok


# --------------------------------------------------------------------------------------------
# Pooling
# --------------------------------------------------------------------------------------------


def pool_quads(
    dense: torch.Tensor,
    quads: np.ndarray,
    image_size: tuple[int, int],
    pooling: str = "gem",
    p: float = 3.0,
    grid: int = 16,
    normalize: bool = True,
) -> np.ndarray:
    """Pool a dense map (1,D,h,w) over quads given in pixels of an image of size (W,H) → (D,M)."""
    if pooling not in POOLINGS:
        raise ValueError(f"Unknown pooling '{pooling}'; expected one of {POOLINGS}")
    if pooling == "gem" and not p > 0:
        raise ValueError(f"GeM exponent p must be > 0, got {p}")
    if dense.ndim == 3:
        dense = dense[None]
    D = dense.shape[1]
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    M = len(quads)
    if M == 0:
        return np.zeros((D, 0), np.float32)
    W, H = image_size
    pts, ok = quad_sample_points(quads, grid)
    # Pixel-centre convention: pixel x covers [x-0.5, x+0.5]; grid_sample(align_corners=False)
    # maps -1/+1 to the outer edges of the border pixels, independently of the map resolution.
    norm = np.stack([(pts[..., 0] + 0.5) / W * 2 - 1, (pts[..., 1] + 0.5) / H * 2 - 1], -1)
    inside = (np.abs(norm) <= 1.0).all(-1)  # (M, G)
    visible = inside.mean(1)
    outside = ok & (visible == 0)
    if (~ok).any() or outside.any():
        logger.debug(
            "Box descriptors: %d degenerate and %d out-of-image quads get zero descriptors",
            int((~ok).sum()),
            int(outside.sum()),
        )
    ok = ok & ~outside
    norm = np.clip(np.nan_to_num(norm, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    g = torch.from_numpy(norm.astype(np.float32)).to(dense.device, dense.dtype)
    samples = F.grid_sample(
        dense, g[None], mode="bilinear", padding_mode="border", align_corners=False
    )[0]  # (D, M, G)
    weights = torch.from_numpy(inside.astype(np.float32)).to(samples)
    # Points outside the image are clamped to the border; weight them down so that a box half
    # out of the frame is described by its visible part (all points if none is visible).
    wsum = weights.sum(1, keepdim=True)
    weights = torch.where(
        wsum > 0, weights / wsum.clamp_min(1.0), torch.full_like(weights, 1 / g.shape[1])
    )
    if pooling == "gem":
        # Signed GeM: GeM of the positive part minus GeM of the negative part. Equals the usual
        # GeM on non-negative maps (D2-Net after ReLU, raw) and keeps the negative half of signed
        # maps (ALIKED); p = 1 is exactly average pooling in both cases.
        wts = weights[None]
        pos = (samples.clamp_min(0).pow(p) * wts).sum(-1).clamp_min(0).pow(1.0 / p)
        neg = ((-samples).clamp_min(0).pow(p) * wts).sum(-1).clamp_min(0).pow(1.0 / p)
        pooled = pos - neg
    else:
        pooled = (samples * weights[None]).sum(-1)
    desc = pooled.detach().cpu().numpy().astype(np.float32)  # (D, M)
    desc[:, ~ok] = 0.0
    desc = np.nan_to_num(desc, nan=0.0, posinf=0.0, neginf=0.0)
    if normalize:
        n = np.linalg.norm(desc, axis=0, keepdims=True)
        desc = np.where(n > 1e-12, desc / np.maximum(n, 1e-12), 0.0).astype(np.float32)
    return desc


# --------------------------------------------------------------------------------------------
# Backbones
# --------------------------------------------------------------------------------------------


class DenseBackbone:
    """A dense descriptor map producer: ``backbone(image_rgb_uint8) -> torch (1, D, h, w)``."""

    name = "base"
    dim = 0

    def __init__(self, resize_max: int | None = 640):
        self.resize_max = resize_max

    @classmethod
    def resolve_weights(cls, conf: dict, weights_dir: str | Path) -> dict:
        """The descriptor conf with this backbone's weights pointed into weights_dir."""
        return conf

    def settings(self) -> dict:
        """JSON-serialisable settings stored in the object store attrs."""
        return {"backbone": self.name, "dim": self.dim, "resize_max": self.resize_max}

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        """Dense descriptor map (1, D, h, w) of an image resized to at most ``resize_max``."""
        image = resize_max(as_rgb(image, convert=True), self.resize_max)
        with torch.inference_mode():
            return self._dense(image)

    def _dense(self, image: np.ndarray) -> torch.Tensor:
        raise NotImplementedError


def _weights_or_error(backbone: str, weights: str | Path | None, filename: str) -> Path:
    """A backbone's local weights file; one that is never downloaded must be given or set."""
    path = weights_file(backbone, filename, weights)
    if path is None:
        raise FileNotFoundError(
            f"Weights of box-descriptor backbone '{backbone}' ({filename}) are not downloaded: "
            f"set the descriptor conf 'weights' or ${WEIGHTS_DIR_ENV} (holding {backbone}/)"
        )
    return path


class AlikedBackbone(DenseBackbone):
    """kornia ALIKED's L2-normalised dense feature map (128-d for n16/n32, 64 for t16).

    Runs on ``device`` (None: CUDA when available); the map stays there for the pooling.
    """

    name = "aliked"

    @classmethod
    def resolve_weights(cls, conf: dict, weights_dir: str | Path) -> dict:
        """Without weights of its own: weights_dir/aliked/MODEL_NAME.pth."""
        if conf.get("weights") is None:
            name = conf.get("model_name", "aliked-n16")
            conf["weights"] = str(Path(weights_dir) / "aliked" / f"{name}.pth")
        return conf

    def __init__(
        self,
        weights: str | Path | None = None,
        model_name: str = "aliked-n16",
        resize_max: int | None = 640,
        device: str | None = None,
    ):
        super().__init__(resize_max)
        self.model_name = model_name
        self.weights = weights_file("aliked", f"{model_name}.pth", weights)
        self.device = resolve_device(device)
        self.net = load_aliked(model_name, self.weights).to(self.device)
        self.dim = int(self.net.conv1.out_channels * 4)

    def settings(self) -> dict:
        """JSON-serialisable settings stored in the object store attrs."""
        source = str(self.weights) if self.weights is not None else "kornia pretrained"
        return {**super().settings(), "model_name": self.model_name, "weights": source}

    def _dense(self, image: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float().to(self.device) / 255.0
        fmap, _ = self.net.extract_dense_map(x)
        return fmap


def _d2net_layers() -> nn.Sequential:
    """VGG16 conv1_1 … conv4_3 (+ReLU) as D2-Net at test time (pool3 avg/1, dilated conv4)."""

    def conv(cin: int, cout: int, dil: int = 1) -> nn.Conv2d:
        return nn.Conv2d(cin, cout, 3, padding=dil, dilation=dil)

    r = nn.ReLU
    return nn.Sequential(
        conv(3, 64), r(), conv(64, 64), r(), nn.MaxPool2d(2, 2),
        conv(64, 128), r(), conv(128, 128), r(), nn.MaxPool2d(2, 2),
        conv(128, 256), r(), conv(256, 256), r(), conv(256, 256), r(), nn.AvgPool2d(2, stride=1),
        conv(256, 512, 2), r(), conv(512, 512, 2), r(), conv(512, 512, 2), r(),
    )  # fmt: skip


class D2NetModel(nn.Module):
    """D2-Net's dense feature extractor; state-dict keys ``dense_feature_extraction.model.N.*``."""

    def __init__(self):
        super().__init__()
        self.dense_feature_extraction = nn.Module()
        self.dense_feature_extraction.model = _d2net_layers()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Dense 512-d feature map of a preprocessed image batch (N, 3, H, W), at 1/4 resolution."""
        return self.dense_feature_extraction.model(x)


def load_d2net_state(path: str | Path) -> dict:
    """Read a D2-Net checkpoint (``{'model': sd}`` or a bare state dict) into D2NetModel keys."""
    ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    state = ckpt.get("model", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise RuntimeError(f"Not a D2-Net checkpoint (no state dict): {path}")
    out = {}
    for k, v in state.items():
        if "dense_feature_extraction.model." in k:
            out[
                "dense_feature_extraction.model." + k.split("dense_feature_extraction.model.")[-1]
            ] = v
        elif k.startswith("model."):
            out["dense_feature_extraction." + k] = v
        elif k.split(".")[0].isdigit():
            out["dense_feature_extraction.model." + k] = v
    return out


class D2NetBackbone(DenseBackbone):
    """D2-Net (VGG16 to conv4_3, caffe preprocessing) 512-d dense map at 1/4 resolution, on
    ``device`` (None: CUDA when available)."""

    name = "d2net"
    dim = 512

    def __init__(
        self,
        weights: str | Path | None = None,
        resize_max: int | None = 640,
        device: str | None = None,
    ):
        super().__init__(resize_max)
        self.device = resolve_device(device)
        self.weights = _weights_or_error("d2net", weights, "d2_tf.pth")
        self.net = D2NetModel()
        try:
            self.net.load_state_dict(load_d2net_state(self.weights), strict=True)
        except Exception as e:
            raise RuntimeError(f"Cannot load D2-Net weights from {self.weights}: {e}") from e
        self.net.eval().to(self.device)

    def settings(self) -> dict:
        """JSON-serialisable settings stored in the object store attrs."""
        return {**super().settings(), "weights": str(self.weights)}

    def _dense(self, image: np.ndarray) -> torch.Tensor:
        bgr = image[..., ::-1].astype(np.float32) - np.array([103.939, 116.779, 123.68], np.float32)
        x = torch.from_numpy(np.ascontiguousarray(bgr)).permute(2, 0, 1)[None]
        return self.net(x.to(self.device))


class RawBackbone(DenseBackbone):
    """Weight-free dense map: soft-binned gradient orientations at 2 scales + Lab colour (D=19)."""

    name = "raw"

    def __init__(self, resize_max: int | None = 640, n_bins: int = 8, sigmas: tuple = (1.5, 4.0)):
        super().__init__(resize_max)
        self.n_bins = n_bins
        self.sigmas = tuple(float(s) for s in sigmas)
        self.dim = n_bins * len(self.sigmas) + 3

    def settings(self) -> dict:
        """JSON-serialisable settings stored in the object store attrs."""
        return {**super().settings(), "n_bins": self.n_bins, "sigmas": list(self.sigmas)}

    def _dense(self, image: np.ndarray) -> torch.Tensor:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        channels = []
        for sigma in self.sigmas:
            g = cv2.GaussianBlur(gray, (0, 0), sigma * 0.5)
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
            mag = np.sqrt(gx * gx + gy * gy)
            # Orientation modulo pi (contrast-invariant: day/night polarity flips).
            t = (np.arctan2(gy, gx) % np.pi) / np.pi * self.n_bins
            b0 = np.floor(t).astype(np.int64) % self.n_bins
            w1 = (t - np.floor(t)).astype(np.float32)
            a0, a1 = mag * (1 - w1), mag * w1
            b1 = (b0 + 1) % self.n_bins
            hist = np.stack(
                [
                    cv2.GaussianBlur(
                        np.where(b0 == k, a0, 0) + np.where(b1 == k, a1, 0), (0, 0), sigma
                    )
                    for k in range(self.n_bins)
                ]
            ).astype(np.float32)
            hist /= hist.sum(0, keepdims=True) + 1e-3  # local contrast normalisation
            channels.append(np.sqrt(hist))  # RootSIFT-like
        lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32) / 255.0
        lab = cv2.GaussianBlur(lab, (0, 0), self.sigmas[0])
        channels.append(lab.transpose(2, 0, 1))
        dense = np.concatenate(channels, 0)
        return torch.from_numpy(np.ascontiguousarray(dense))[None]


def backbone_class(name: str) -> type[DenseBackbone]:
    """The DenseBackbone class of a backbone name ('aliked', 'd2net' or 'raw')."""
    classes = {c.name: c for c in (AlikedBackbone, D2NetBackbone, RawBackbone)}
    if name not in classes:
        raise ValueError(f"Unknown box-descriptor backbone '{name}'; expected one of {BACKBONES}")
    return classes[name]


@functools.lru_cache(maxsize=4)
def _cached_backbone(name: str, weights: str | None, kwargs: tuple) -> DenseBackbone:
    kw = dict(kwargs)
    if name == "aliked":
        return AlikedBackbone(weights=weights, **kw)
    if name == "d2net":
        return D2NetBackbone(weights=weights, **kw)
    if name == "raw":
        if weights is not None:
            logger.warning("Backbone 'raw' takes no weights; ignoring %s", weights)
        kw.pop("device", None)  # numpy maps: nothing to place
        return RawBackbone(**kw)
    raise ValueError(f"Unknown box-descriptor backbone '{name}'; expected one of {BACKBONES}")


def get_backbone(name: str, weights: str | Path | None = None, **kwargs) -> DenseBackbone:
    """A (cached) dense backbone by name: 'aliked', 'd2net' or 'raw'."""
    kw = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in kwargs.items()))
    return _cached_backbone(name, None if weights is None else str(weights), kw)


def describe_boxes(
    image: np.ndarray,
    quads: np.ndarray,
    backbone: str | DenseBackbone = "raw",
    pooling: str = "gem",
    p: float = 3.0,
    grid: int = 16,
    dense: torch.Tensor | None = None,
    weights: str | Path | None = None,
) -> np.ndarray:
    """L2-normalised box descriptors (D, M) float32 of quads (M,4,2) on an RGB image."""
    bb = get_backbone(backbone, weights) if isinstance(backbone, str) else backbone
    h, w = np.asarray(image).shape[:2]
    quads = np.asarray(quads, np.float32).reshape(-1, 4, 2)
    if len(quads) == 0:
        return np.zeros((bb.dim, 0), np.float32)
    if dense is None:
        dense = bb(image)
    return pool_quads(dense, quads, (w, h), pooling=pooling, p=p, grid=grid)
