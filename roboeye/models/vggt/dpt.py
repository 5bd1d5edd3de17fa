"""DPT feature extractor of the VGGT track head (``DPTHead(feature_only=True, down_ratio=2)``).

Paper: "Vision Transformers for Dense Prediction" (Ranftl et al., ICCV 2021). Written from the
documented behaviour of ``facebookresearch/vggt:vggt/heads/dpt_head.py``; attribute names equal
the checkpoint keys under ``track_head.feature_extractor.``.

Legend: B batch, S frames, P tokens per frame, C channels, h/w patch grid, H/W image size.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(x)))) + relu(x)``.

    The official unit uses an in-place ReLU, so its skip branch carries ``relu(x)``, not ``x``;
    this reproduces that result without mutating the input.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """``[+ RCU1(skip)] -> RCU2 -> bilinear (align_corners=True) -> out_conv 1x1``."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)

    def forward(
        self, x: torch.Tensor, skip: torch.Tensor | None = None, size: Sequence[int] | None = None
    ) -> torch.Tensor:
        if self.resConfUnit1 is not None:
            if skip is None:
                raise ValueError("this fusion block has a residual branch and needs a skip input")
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    """Submodule container, so keys read ``scratch.layer{1..4}_rn``, ``scratch.refinenet{1..4}`` and
    ``scratch.output_conv1``.
    """

    def __init__(self, in_channels: Sequence[int], features: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(in_channels[0], features, kernel_size=3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(in_channels[1], features, kernel_size=3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(in_channels[2], features, kernel_size=3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(in_channels[3], features, kernel_size=3, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)


class DPTFeatureExtractor(nn.Module):
    """Four aggregator layers -> one (B, S, features, H/down, W/down) feature map per frame."""

    def __init__(
        self,
        dim_in: int,
        patch_size: int = 14,
        features: int = 128,
        out_channels: Sequence[int] = (256, 512, 1024, 1024),
        intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23),
        down_ratio: int = 2,
    ) -> None:
        super().__init__()
        if len(out_channels) != 4 or len(intermediate_layer_idx) != 4:
            raise ValueError(
                f"need 4 out_channels and 4 layers, got {list(out_channels)} and "
                f"{list(intermediate_layer_idx)}"
            )
        self.patch_size = patch_size
        self.down_ratio = down_ratio
        self.intermediate_layer_idx = tuple(intermediate_layer_idx)
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, oc, kernel_size=1) for oc in out_channels])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4),  # x4
                nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2),  # x2
                nn.Identity(),  # x1
                nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),  # x1/2
            ]
        )
        self.scratch = _Scratch(out_channels, features)

    def forward(
        self,
        aggregated_tokens_list: Sequence[torch.Tensor | None],
        image_hw: tuple[int, int],
        patch_start_idx: int,
    ) -> torch.Tensor:
        """Args: aggregator outputs (each (B, S, P, 2C)); image (H, W); index of the first patch token.

        Returns (B, S, features, H/down_ratio, W/down_ratio).
        """
        H, W = image_hw
        h, w = H // self.patch_size, W // self.patch_size
        levels = []
        for j, layer_idx in enumerate(self.intermediate_layer_idx):
            tokens = aggregated_tokens_list[layer_idx]
            if tokens is None:
                raise ValueError(f"aggregator layer {layer_idx} was not computed")
            B, S = tokens.shape[:2]
            x = tokens[:, :, patch_start_idx:].reshape(B * S, h * w, -1)  # (B*S, hw, 2C)
            x = self.norm(x)
            x = x.permute(0, 2, 1).reshape(B * S, -1, h, w)  # (B*S, 2C, h, w)
            x = self.projects[j](x)  # (B*S, out_j, h, w)
            levels.append(self.resize_layers[j](x))
        sc = self.scratch
        l1, l2, l3, l4 = (
            sc.layer1_rn(levels[0]),
            sc.layer2_rn(levels[1]),
            sc.layer3_rn(levels[2]),
            sc.layer4_rn(levels[3]),
        )
        out = sc.refinenet4(l4, size=l3.shape[2:])
        out = sc.refinenet3(out, l3, size=l2.shape[2:])
        out = sc.refinenet2(out, l2, size=l1.shape[2:])
        out = sc.refinenet1(out, l1)
        out = sc.output_conv1(out)  # (B*S, F, 8h, 8w)
        size = (int(h * self.patch_size / self.down_ratio), int(w * self.patch_size / self.down_ratio))
        out = F.interpolate(out, size=size, mode="bilinear", align_corners=True)  # (B*S, F, H/2, W/2)
        return out.reshape(B, S, *out.shape[1:])  # (B, S, F, H/2, W/2)
