"""A small image backbone shared by all cameras (stand-in for the paper's ResNet-50).

Three stages at strides 2, 4, 8 and a one-step FPN that brings stride 8 back to the output
stride (4 by default, 8 for the paper-sized variant). About 0.2 M parameters at the CPU
default; trained from scratch (there are no pretrained weights on this machine).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import MapModelConfig


def conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv_bn(cin, cout, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = None if (cin == cout and stride == 1) else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


class ImageBackbone(nn.Module):
    """(N, 3, H, W) float images in [-0.5, 0.5] -> (N, feat_channels, H/s, W/s)."""

    MEAN = 0.5

    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        c1, c2, c3 = cfg.backbone_channels
        self.stride = cfg.feat_stride
        self.stem = conv_bn(3, c1, stride=2)  # /2
        self.stage2 = ResBlock(c1, c2, stride=2)  # /4
        self.stage3 = nn.Sequential(ResBlock(c2, c3, stride=2), ResBlock(c3, c3))  # /8
        self.lat3 = nn.Conv2d(c3, cfg.feat_channels, 1)
        self.lat2 = nn.Conv2d(c2, cfg.feat_channels, 1) if self.stride == 4 else None
        self.out = conv_bn(cfg.feat_channels, cfg.feat_channels)
        # Coordinates of each pixel help a fixed rig: the image row says a lot about depth.
        self.coord = nn.Conv2d(2, cfg.feat_channels, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x2 = self.stage2(self.stem(images))
        x3 = self.stage3(x2)
        y = self.lat3(x3)
        if self.lat2 is not None:
            y = F.interpolate(y, size=x2.shape[-2:], mode="bilinear", align_corners=False) + self.lat2(x2)
        h, w = y.shape[-2:]
        ys = torch.linspace(-1, 1, h, device=y.device, dtype=y.dtype)
        xs = torch.linspace(-1, 1, w, device=y.device, dtype=y.dtype)
        coords = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), 0)[None]
        return self.out(y + self.coord(coords))


def images_to_tensor(images, device="cpu") -> torch.Tensor:
    """uint8 (..., K, H, W, 3) numpy/torch -> float (..., K, 3, H, W) in [-0.5, 0.5]."""
    t = torch.as_tensor(images, device=device)
    t = t.movedim(-1, -3).float().div_(255.0).sub_(ImageBackbone.MEAN)
    return t
