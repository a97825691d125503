"""The WDR network (docs/method.md, "Network"): backbone C3–C5 → FPN P3–P7 → shared two-tower head.

Per level and cell, per class: one objectness logit and 16 offsets (x of the 8 corners, then y),
times a learnable scale per level. ``decode`` turns offsets into internal-image pixels; it is the one
implementation used by the losses and inside the exported graph.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from export.backbones import create_backbone
from flightpose.core.geometry import NUM_KEYPOINTS
from flightpose.core.grid import level_grid

ALL_LEVELS = ("P3", "P4", "P5", "P6", "P7")
LEVEL_STRIDES = {"P3": 8, "P4": 16, "P5": 32, "P6": 64, "P7": 128}
OBJECTNESS_PRIOR = 0.01  # bias −log((1−π)/π) = −4.595 (RetinaNet / FCOS)


def reference_size(stride: int) -> float:
    """s_k = 4·σ_k: 32, 64, 128, 256, 512 for P3..P7."""
    return 4.0 * stride


def cell_centres(rows: int, cols: int, stride: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(rows·cols, 2) cell centres (j·σ + σ/2, i·σ + σ/2), cell index i·cols + j."""
    j = torch.arange(cols, device=device, dtype=dtype) * stride + stride / 2
    i = torch.arange(rows, device=device, dtype=dtype) * stride + stride / 2
    return torch.stack(torch.meshgrid(j, i, indexing="xy"), dim=-1).reshape(-1, 2)


def decode(offsets: torch.Tensor, centres: torch.Tensor, ref_size: float) -> torch.Tensor:
    """Offsets (B, N, C, 8, 2) → corner pixels: ``u = off_x·s_k + c_x``, ``v = off_y·s_k + c_y``."""
    return offsets * ref_size + centres.view(1, -1, 1, 1, 2)


class FPN(nn.Module):
    """Lateral 1×1 + top-down sum + 3×3 output on C3–C5; P6 = 3×3/2 on C5, P7 = 3×3/2 on ReLU(P6)."""

    def __init__(self, in_channels: Sequence[int], channels: int, levels: Sequence[str]):
        super().__init__()
        self.levels = tuple(levels)
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1) for _ in in_channels)
        need6 = "P6" in self.levels or "P7" in self.levels
        self.p6 = nn.Conv2d(in_channels[2], channels, 3, 2, 1) if need6 else None
        self.p7 = nn.Conv2d(channels, channels, 3, 2, 1) if "P7" in self.levels else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.zeros_(m.bias)

    def forward(self, feats):
        c3, c4, c5 = feats
        l5 = self.lateral[2](c5)
        l4 = self.lateral[1](c4) + F.interpolate(l5, size=c4.shape[-2:], mode="nearest")
        l3 = self.lateral[0](c3) + F.interpolate(l4, size=c3.shape[-2:], mode="nearest")
        out = {"P3": self.output[0](l3), "P4": self.output[1](l4), "P5": self.output[2](l5)}
        if self.p6 is not None:
            out["P6"] = self.p6(c5)
            if self.p7 is not None:
                out["P7"] = self.p7(F.relu(out["P6"]))
        return [out[name] for name in self.levels]


def gn_groups_for(channels: int, groups: int) -> int:
    """The largest divisor of ``channels`` up to ``groups`` that leaves ≥ 2 channels per group: with one
    channel per group a 1×1 level (P7 of a small input) at batch 1 would normalise to a constant."""
    return max(g for g in range(1, min(groups, max(1, channels // 2)) + 1) if channels % g == 0)


def _tower(c_in: int, channels: int, depth: int, groups: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(depth):
        layers += [
            nn.Conv2d(c_in if i == 0 else channels, channels, 3, padding=1),
            nn.GroupNorm(gn_groups_for(channels, groups), channels),
            nn.ReLU(inplace=True),
        ]
    return nn.Sequential(*layers)


class Head(nn.Module):
    """Two towers (objectness, pose) of ``depth`` × [3×3 conv, GroupNorm, ReLU], shared by all levels."""

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        channels: int = 256,
        depth: int = 4,
        gn_groups: int = 32,
        num_levels: int = 5,
    ):
        super().__init__()
        self.num_classes = num_classes
        self.cls_tower = _tower(in_channels, channels, depth, gn_groups)
        self.pose_tower = _tower(in_channels, channels, depth, gn_groups)
        c = channels if depth else in_channels
        self.objectness = nn.Conv2d(c, num_classes, 3, padding=1)
        self.offsets = nn.Conv2d(c, 2 * NUM_KEYPOINTS * num_classes, 3, padding=1)
        self.scales = nn.Parameter(torch.ones(num_levels))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.01)
                nn.init.zeros_(m.bias)
        nn.init.constant_(self.objectness.bias, -math.log((1 - OBJECTNESS_PRIOR) / OBJECTNESS_PRIOR))

    def forward(self, x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """One level → logits (B, H·W, C), offsets (B, H·W, C, 8, 2)."""
        b, _, h, w = x.shape
        logits = self.objectness(self.cls_tower(x)).permute(0, 2, 3, 1).reshape(b, h * w, self.num_classes)
        off = self.offsets(self.pose_tower(x)) * self.scales[k]
        # channels per class: x0..x7, y0..y7 → (B, C, 2, 8, H, W) → (B, H, W, C, 8, 2)
        off = off.view(b, self.num_classes, 2, NUM_KEYPOINTS, h, w).permute(0, 4, 5, 1, 3, 2)
        return logits, off.reshape(b, h * w, self.num_classes, NUM_KEYPOINTS, 2)


@torch.no_grad()
def rescale_keypoint_offsets(head: Head, scale: float) -> None:
    """Re-express a trained head for keypoints ``c + scale·(p − c)`` (c the corners' mean) and reference
    sizes ``scale`` times the old (they follow the keypoints: WDRNet ``reference_scale``): per cell, the
    new corner pixels are the old ones' mean plus ``scale`` times each one's offset from it — exact in
    the image for the corners the head predicted (a warm start for new keypoints,
    TrainConfig.keypoint_scale). Decoding is affine in the offsets (``u = o·s_k + c``), so the last
    conv's filters per class and axis become ``((1 − scale)·mean_j W_j + scale·W_k) / scale``."""
    if not scale > 0:
        raise ValueError(f"scale: expected > 0, found {scale}")
    for p in (head.offsets.weight, head.offsets.bias):
        v = p.view(head.num_classes, 2, NUM_KEYPOINTS, *p.shape[1:])
        mean = v.mean(dim=2, keepdim=True)
        v.copy_(((1.0 - scale) * mean + scale * v) / scale)


class WDRNet(nn.Module):
    """Backbone + FPN + head. ``forward(x)`` → list over levels of (logits, offsets) (undecoded)."""

    def __init__(
        self,
        backbone: str = "darknet53",
        num_classes: int = 1,
        levels: Sequence[str] = ALL_LEVELS,
        backbone_width: float = 1.0,
        fpn_channels: int = 256,
        head_channels: int = 256,
        head_depth: int = 4,
        gn_groups: int = 32,
        pretrained: bool = False,
        reference_scale: float = 1.0,
    ):
        super().__init__()
        bad = [name for name in levels if name not in LEVEL_STRIDES]
        if bad or not levels:
            raise ValueError(
                f"levels: expected a non-empty subset of {list(ALL_LEVELS)}, found {list(levels)}"
            )
        self.levels = tuple(sorted(levels, key=ALL_LEVELS.index))
        self.strides = tuple(LEVEL_STRIDES[name] for name in self.levels)
        # × the keypoints' scale (TrainConfig.keypoint_scale): the corner spread of a target, and so its
        # levels (the ensemble-aware quotas), stays what it is with the paper's box corners
        self.reference_sizes = tuple(reference_size(s) * float(reference_scale) for s in self.strides)
        self.num_classes = num_classes
        extra = {"pretrained": True} if pretrained else {}
        self.backbone = create_backbone(backbone, width=backbone_width, **extra)
        self.fpn = FPN(self.backbone.out_channels, fpn_channels, self.levels)
        self.head = Head(fpn_channels, num_classes, head_channels, head_depth, gn_groups, len(self.levels))

    def forward(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        feats = self.fpn(self.backbone(x))
        return [self.head(f, k) for k, f in enumerate(feats)]

    def decode_all(self, outputs, input_size: tuple[int, int]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(logits, offsets) per level → (logits, corner pixels) per level."""
        decoded = []
        for (logits, off), stride, ref in zip(outputs, self.strides, self.reference_sizes, strict=True):
            rows, cols = level_grid(input_size, stride)
            decoded.append(
                (logits, decode(off, cell_centres(rows, cols, stride, off.device, off.dtype), ref))
            )
        return decoded


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_bgr_uint8(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) BGR → float (B, 3, H, W) RGB, /255, ImageNet mean/std (as the graph does)."""
    x = images.flip(-1).permute(0, 3, 1, 2).float()
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1) * 255.0
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1) * 255.0
    return (x - mean) / std


class DeployModel(nn.Module):
    """The exported graph: uint8 NHWC BGR in; per level sigmoid scores and decoded corners out."""

    def __init__(self, net: WDRNet, input_size: tuple[int, int]):
        super().__init__()
        self.net = net
        self.input_size = tuple(input_size)
        for k, (_name, stride) in enumerate(zip(net.levels, net.strides, strict=True)):
            rows, cols = level_grid(self.input_size, stride)
            self.register_buffer(f"centres{k}", cell_centres(rows, cols, stride), persistent=False)

    def forward(self, image: torch.Tensor):
        outs = []
        for k, (logits, off) in enumerate(self.net(normalize_bgr_uint8(image))):
            outs += [
                torch.sigmoid(logits),
                decode(off, getattr(self, f"centres{k}"), self.net.reference_sizes[k]),
            ]
        return tuple(outs)
