"""Bilinear sampling in pixel units with the align_corners=True convention (``x * 2/(W-1) - 1``).

Coordinates are cast to the sampled tensor's dtype first, as the official ``bilinear_sampler`` does
(this matters only when float32 tables are sampled at float64 coordinates).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bilinear_sampler(inp: torch.Tensor, coords: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """inp (B, C, H, W), coords (B, h, w, 2) as pixel (x, y) -> (B, C, h, w)."""
    H, W = inp.shape[-2:]
    coords = coords.detach().to(device=inp.device, dtype=inp.dtype)
    scale = torch.tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)], device=coords.device, dtype=coords.dtype)
    grid = coords * scale - 1
    return F.grid_sample(inp, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)


def sample_features4d(inp: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """inp (B, C, H, W), coords (B, N, 2) pixel (x, y) -> (B, N, C), border padding."""
    B = inp.shape[0]
    feats = bilinear_sampler(inp, coords.unsqueeze(2))  # (B, C, N, 1)
    return feats.permute(0, 2, 1, 3).reshape(B, -1, feats.shape[1] * feats.shape[3])  # (B, N, C)
