"""Conv patch embedding: (B, 3, H, W) -> (B, h*w, C), row-major (key ``proj``)."""

from __future__ import annotations

import torch
from torch import nn


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, _, H, W = x.shape
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size ({H}, {W}) must be a multiple of patch size {self.patch_size}")
        x = self.proj(x)  # (B, C, h, w)
        return x.flatten(2).transpose(1, 2)  # (B, h*w, C)
