"""EfficientNet-Lite (Tan and Le, "EfficientNet: Rethinking Model Scaling for CNNs", ICML 2019,
https://arxiv.org/abs/1905.11946; Lite variants from ``tensorflow/tpu``'s ``efficientnet/lite``), as a
feature extractor: the classifier is not built.

Attribute names are the keys of the PyTorch port's checkpoints (``ml-illustrated/EfficientNet-Lite-PyTorch``,
after ``lukemelas/EfficientNet-PyTorch``: ``_conv_stem``, ``_blocks.{i}._expand_conv``, ...), so the
shipped weights load strictly (``checkpoint.py``). Convolutions pad like TensorFlow's ``SAME`` (more on
the bottom/right when the total is odd), which the weights were trained with, computed per input size.

Legend: B images, C channels, H x W the input, h x w the feature map (H/32 x W/32, rounded up).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import EfficientNetLiteConfig, StageConfig


class SamePadConv2d(nn.Conv2d):
    """``nn.Conv2d`` with TensorFlow ``SAME`` padding: output size = ceil(input / stride)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, **kwargs
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, padding=0, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pads = []
        for size, k, s in zip(x.shape[:-3:-1], self.kernel_size[::-1], self.stride[::-1], strict=True):
            total = max((math.ceil(size / s) - 1) * s + k - size, 0)  # width first, as F.pad wants
            pads += [total // 2, total - total // 2]
        return super().forward(F.pad(x, pads))


class MBConvBlock(nn.Module):
    """Inverted residual: 1x1 expansion, kxk depthwise, 1x1 projection; identity skip when shapes allow."""

    def __init__(
        self, in_channels: int, out_channels: int, stage: StageConfig, stride: int, eps: float
    ) -> None:
        super().__init__()
        mid = in_channels * stage.expand_ratio
        self._expand_conv = (
            SamePadConv2d(in_channels, mid, 1, bias=False) if stage.expand_ratio != 1 else None
        )
        self._bn0 = nn.BatchNorm2d(mid, eps=eps) if stage.expand_ratio != 1 else None
        self._depthwise_conv = SamePadConv2d(mid, mid, stage.kernel_size, stride, groups=mid, bias=False)
        self._bn1 = nn.BatchNorm2d(mid, eps=eps)
        self._project_conv = SamePadConv2d(mid, out_channels, 1, bias=False)
        self._bn2 = nn.BatchNorm2d(out_channels, eps=eps)
        self.skip = stride == 1 and in_channels == out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = x
        if self._expand_conv is not None:
            out = F.relu6(self._bn0(self._expand_conv(out)))  # (B, mid, H, W)
        out = F.relu6(self._bn1(self._depthwise_conv(out)))  # (B, mid, H/s, W/s)
        out = self._bn2(self._project_conv(out))  # (B, out, H/s, W/s), linear bottleneck
        return out + x if self.skip else out


class EfficientNetLite(nn.Module):
    def __init__(self, cfg: EfficientNetLiteConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self._conv_stem = SamePadConv2d(3, cfg.stem_channels, 3, 2, bias=False)
        self._bn0 = nn.BatchNorm2d(cfg.stem_channels, eps=cfg.bn_eps)
        blocks = []
        for stage in cfg.stages:
            for i in range(stage.repeats):
                first = i == 0
                blocks.append(
                    MBConvBlock(
                        stage.in_channels if first else stage.out_channels,
                        stage.out_channels,
                        stage,
                        stage.stride if first else 1,
                        cfg.bn_eps,
                    )
                )
        self._blocks = nn.ModuleList(blocks)
        self._conv_head = SamePadConv2d(cfg.stages[-1].out_channels, cfg.head_channels, 1, bias=False)
        self._bn1 = nn.BatchNorm2d(cfg.head_channels, eps=cfg.bn_eps)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3, H, W), normalised as ``preprocess`` does -> the last feature map (B, C, h, w), >= 0."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected a (B, 3, H, W) batch, got shape {tuple(x.shape)}")
        x = F.relu6(self._bn0(self._conv_stem(x)))  # (B, 32, H/2, W/2)
        for block in self._blocks:
            x = block(x)  # (B, C_i, ., .)
        return F.relu6(self._bn1(self._conv_head(x)))  # (B, C, h, w)
