"""WindowNet: a small CenterNet-style window detector in plain torch (no torchvision).

Outputs at stride 4: a centre heatmap per class (logits, ``n_classes`` channels, 1 for the
single-class window checkpoints), log width/height (2 channels, in units of output cells) and
the sub-cell centre offset (2 channels, in cells), shared by the classes.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

STRIDE = 4


def conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    """Conv + BatchNorm + ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ResBlock(nn.Module):
    """Two 3x3 convs with an identity shortcut."""

    def __init__(self, c: int):
        super().__init__()
        self.c1 = conv_bn(c, c)
        self.c2 = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Residual forward."""
        return F.relu(x + self.c2(self.c1(x)), inplace=True)


class WindowNet(nn.Module):
    """Strided conv encoder to stride 32 and a top-down pyramid back to stride 4."""

    def __init__(
        self,
        widths: tuple[int, ...] = (24, 48, 96, 144, 192),
        blocks: tuple[int, ...] = (0, 1, 2, 2, 1),
        neck: int = 64,
        n_classes: int = 1,
    ):
        super().__init__()
        self.n_classes = int(n_classes)
        self.config = {"widths": list(widths), "blocks": list(blocks), "neck": neck}
        if self.n_classes != 1:
            self.config["n_classes"] = self.n_classes
        stages = []
        cin = 3
        for w, b in zip(widths, blocks):
            layers = [conv_bn(cin, w, stride=2)] + [ResBlock(w) for _ in range(b)]
            stages.append(nn.Sequential(*layers))
            cin = w
        self.stages = nn.ModuleList(stages)
        # lateral 1x1 convs for strides 4, 8, 16, 32
        self.lateral = nn.ModuleList([nn.Conv2d(w, neck, 1) for w in widths[1:]])
        self.smooth = nn.ModuleList([conv_bn(neck, neck) for _ in widths[1:-1]])
        self.head = nn.Sequential(conv_bn(neck, neck), nn.Conv2d(neck, self.n_classes + 4, 1))
        nn.init.constant_(self.head[-1].bias, 0.0)
        with torch.no_grad():
            self.head[-1].bias[: self.n_classes] = -4.6  # prior 0.01 for the heatmap logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) in [0,1] -> (B,C+4,H/4,W/4): C heat logits, log w, log h, dx, dy."""
        x = (x - 0.45) / 0.25
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        feats = feats[1:]  # strides 4 .. 32
        y = self.lateral[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            lat = self.lateral[i](feats[i])
            y = F.interpolate(y, size=lat.shape[-2:], mode="nearest") + lat
            y = self.smooth[i](y)
        return self.head(y)


class FrozenAlikedNet(nn.Module):
    """ALIKED's first four blocks, pretrained and frozen, under a small trained neck and head.

    Block features at strides 2 (pooled to 4), 8 and 32 are projected to ``neck`` channels,
    summed at stride 4 and decoded by WindowNet's head layout (C heat logits, log w, log h,
    dx, dy). The backbone starts random: ``load_backbone`` reads ALIKED's weights, and a
    checkpoint holds them with the rest.
    """

    BLOCKS = ("block1", "block2", "block3", "block4")

    def __init__(self, model_name: str = "aliked-n16", neck: int = 64, n_classes: int = 1):
        super().__init__()
        import kornia.feature as KF

        aliked = KF.ALIKED(model_name)
        self.n_classes = int(n_classes)
        self.config = {"arch": "aliked-frozen", "model_name": model_name, "neck": int(neck)}
        if self.n_classes != 1:
            self.config["n_classes"] = self.n_classes
        self.backbone = nn.ModuleDict({b: getattr(aliked, b) for b in self.BLOCKS})
        self.pool2, self.pool4 = aliked.pool2, aliked.pool4
        self.backbone.requires_grad_(False)
        widths = [self.backbone[b].bn2.num_features for b in self.BLOCKS[1:]]
        self.lateral = nn.ModuleList([nn.Conv2d(c, neck, 1) for c in widths])
        self.head = nn.Sequential(
            conv_bn(neck, neck), conv_bn(neck, neck), nn.Conv2d(neck, self.n_classes + 4, 1)
        )
        nn.init.constant_(self.head[-1].bias, 0.0)
        with torch.no_grad():
            self.head[-1].bias[: self.n_classes] = -4.6

    def load_backbone(self, path: str | Path) -> None:
        """ALIKED's pretrained weights (a kornia / ALIKED ``.pth``) into the four blocks."""
        sd = torch.load(path, map_location="cpu", weights_only=True)
        own = {k: v for k, v in sd.items() if k.split(".")[0] in self.BLOCKS}
        self.backbone.load_state_dict(own)

    def train(self, mode: bool = True) -> FrozenAlikedNet:
        """Train the neck and head; the backbone's batch norms stay in eval mode."""
        super().train(mode)
        self.backbone.eval()
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) in [0,1] -> (B,C+4,H/4,W/4): C heat logits, log w, log h, dx, dy."""
        b = self.backbone
        with torch.no_grad():
            x2 = b["block2"](self.pool2(b["block1"](x)))
            x3 = b["block3"](self.pool4(x2))
            x4 = b["block4"](self.pool4(x3))
        size = (x.shape[-2] // STRIDE, x.shape[-1] // STRIDE)
        y = F.avg_pool2d(self.lateral[0](x2), 2)[..., : size[0], : size[1]]
        for lat, f in zip(self.lateral[1:], (x3, x4)):
            y = y + F.interpolate(lat(f), size=y.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(y)


def build_model(config: dict | None = None) -> nn.Module:
    """WindowNet (or, with ``arch: aliked-frozen``, a ``FrozenAlikedNet``) from a config dict
    (as stored in checkpoints) or the default."""
    if not config:
        return WindowNet()
    if config.get("arch") == "aliked-frozen":
        return FrozenAlikedNet(
            config["model_name"], int(config["neck"]), int(config.get("n_classes", 1))
        )
    return WindowNet(
        tuple(config["widths"]),
        tuple(config["blocks"]),
        int(config["neck"]),
        int(config.get("n_classes", 1)),
    )


def decode(
    out: torch.Tensor, score_threshold: float = 0.05, topk: int = 500, with_classes: bool = False
) -> tuple[torch.Tensor, ...]:
    """Decode one output map (C+4,h,w) into boxes (M,4) xyxy in input pixels and scores (M,).

    Peaks are taken per class channel; with ``with_classes`` the class index (M,) comes third.
    """
    nc = out.shape[0] - 4
    heat = torch.sigmoid(out[:nc])
    peaks = F.max_pool2d(heat[None], 3, 1, 1)[0]
    heat = torch.where(peaks == heat, heat, torch.zeros_like(heat))
    h, w = heat.shape[-2:]
    flat = heat.flatten()
    k = min(topk * nc, flat.numel())
    scores, idx = torch.topk(flat, k)
    keep = scores >= score_threshold
    scores, idx = scores[keep], idx[keep]
    cls = torch.div(idx, h * w, rounding_mode="floor")
    idx = idx - cls * h * w
    ys = torch.div(idx, w, rounding_mode="floor")
    xs = idx - ys * w
    lw = out[nc].flatten()[idx].clamp(-3.0, 6.0)
    lh = out[nc + 1].flatten()[idx].clamp(-3.0, 6.0)
    dx = out[nc + 2].flatten()[idx]
    dy = out[nc + 3].flatten()[idx]
    # cell (i) covers input pixels [4i - 0.5, 4i + 3.5); its centre is 4i + 1.5
    cx = (xs.float() + dx + 0.5) * STRIDE - 0.5
    cy = (ys.float() + dy + 0.5) * STRIDE - 0.5
    bw = torch.exp(lw) * STRIDE
    bh = torch.exp(lh) * STRIDE
    boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=1)
    return (boxes, scores, cls) if with_classes else (boxes, scores)


@torch.no_grad()
def fuse_batchnorm(model: nn.Module) -> nn.Module:
    """Fold every Conv2d -> BatchNorm2d pair (inside Sequentials) into the conv, for inference."""
    for mod in model.modules():
        if not isinstance(mod, nn.Sequential):
            continue
        names = list(mod._modules)
        for a, b in zip(names[:-1], names[1:]):
            conv, bn = mod._modules[a], mod._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size,
                                  conv.stride, conv.padding, bias=True)  # fmt: skip
                fused.weight.copy_(conv.weight * scale[:, None, None, None])
                fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
                mod._modules[a] = fused
                mod._modules[b] = nn.Identity()
    return model.eval()
