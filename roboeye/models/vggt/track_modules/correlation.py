"""Multi-scale correlation pyramid of the tracker (``CorrBlock``).

Levels are ``avg_pool2d(2, 2)`` (floor) of the normalised feature maps. At level i the (2r+1)^2
window is centred on ``coords / 2^i``; it is *transposed*: element ``[a, b]`` samples
``(x + off_a, y + off_b)`` and is flattened ``a*(2r+1) + b``. Correlations use zeros padding.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .sampling import bilinear_sampler


class CorrBlock:
    def __init__(self, fmaps: torch.Tensor, num_levels: int = 4, radius: int = 4) -> None:
        """fmaps (B, S, C, H, W)."""
        self.num_levels = num_levels
        self.radius = radius
        self.pyramid = [fmaps]
        cur = fmaps
        for _ in range(num_levels - 1):
            B, S, C, H, W = cur.shape
            cur = F.avg_pool2d(cur.reshape(B * S, C, H, W), kernel_size=2, stride=2)
            cur = cur.reshape(B, S, C, *cur.shape[-2:])  # (B, S, C, H/2, W/2)
            self.pyramid.append(cur)
        r = radius
        d = torch.linspace(-r, r, 2 * r + 1, device=fmaps.device, dtype=fmaps.dtype)
        a, b = torch.meshgrid(d, d, indexing="ij")
        self.delta = torch.stack([a, b], dim=-1)  # (2r+1, 2r+1, 2): [a, b] -> (x offset a, y offset b)

    def corr_sample(self, targets: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """targets (B, S, N, C) track features, coords (B, S, N, 2) -> (B, S, N, levels*(2r+1)^2)."""
        B, S, N, C = targets.shape
        w = 2 * self.radius + 1
        out = []
        for i, fmaps in enumerate(self.pyramid):
            _, _, _, H, W = fmaps.shape
            corrs = torch.matmul(targets, fmaps.reshape(B, S, C, H * W)) / math.sqrt(C)  # (B, S, N, HW)
            centroid = coords.reshape(B * S * N, 1, 1, 2) / (2**i)
            window = centroid + self.delta.to(coords.dtype).view(1, w, w, 2)  # (BSN, w, w, 2)
            sampled = bilinear_sampler(corrs.reshape(B * S * N, 1, H, W), window, padding_mode="zeros")
            out.append(sampled.reshape(B, S, N, -1))  # (B, S, N, w*w)
        return torch.cat(out, dim=-1)
