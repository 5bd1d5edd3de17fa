"""2D rotary position embedding of the VGGT aggregator (RoPE base 100, rotate-half form).

Adapted from the description of ``facebookresearch/vggt:vggt/layers/rope.py``
(``RotaryPositionEmbedding2D``, ``PositionGetter``); written from the documented facts.
The first half of ``head_dim`` is rotated by the y position and the second half by x.
Angles are computed in float32 whatever the token dtype (as the official code does).
"""

from __future__ import annotations

import torch
from torch import nn


def patch_positions(
    batch: int, grid_h: int, grid_w: int, num_special: int, device: torch.device
) -> torch.Tensor:
    """Integer (y, x) positions for ``[special tokens, patches (row-major)]``.

    Patches get ``(y, x) + 1``; special tokens (camera, registers) get (0, 0), an identity rotation.
    Returns (batch, num_special + grid_h * grid_w, 2) int64.
    """
    ys = torch.arange(grid_h, device=device)
    xs = torch.arange(grid_w, device=device)
    grid = torch.cartesian_prod(ys, xs) + 1  # (h*w, 2) as (y, x)
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    pos = torch.cat([special, grid], dim=0)  # (P, 2)
    return pos.unsqueeze(0).expand(batch, -1, -1)  # (B, P, 2)


class RotaryPositionEmbedding2D(nn.Module):
    """Applies 2D RoPE to (B, heads, P, head_dim) tokens given (B, P, 2) integer (y, x) positions."""

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        self.frequency = frequency

    def _cos_sin(
        self, dim: int, max_pos: int, device: torch.device, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        exponents = torch.arange(0, dim, 2, device=device).float() / dim
        inv_freq = 1.0 / (self.frequency**exponents)  # (dim/2,) float32
        positions = torch.arange(max_pos, device=device, dtype=torch.float32)
        angles = torch.outer(positions, inv_freq).to(dtype)  # (max_pos, dim/2), float32 island
        angles = torch.cat([angles, angles], dim=-1)  # (max_pos, dim)
        return angles.cos(), angles.sin()

    @staticmethod
    def _rotate_1d(x: torch.Tensor, pos: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        c = cos[pos].unsqueeze(1)  # (B, 1, P, d)
        s = sin[pos].unsqueeze(1)
        x1, x2 = x.chunk(2, dim=-1)
        rotated = torch.cat([-x2, x1], dim=-1)  # rotate-half, non-interleaved
        return x * c + rotated * s

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """tokens (B, H, P, D), positions (B, P, 2) -> (B, H, P, D)."""
        if tokens.shape[-1] % 4:
            raise ValueError(f"head_dim ({tokens.shape[-1]}) must be divisible by 4 for 2D RoPE")
        half = tokens.shape[-1] // 2
        max_pos = int(positions.max()) + 1
        cos, sin = self._cos_sin(half, max_pos, tokens.device, tokens.dtype)
        ty, tx = tokens.chunk(2, dim=-1)  # first half: y, second half: x
        ty = self._rotate_1d(ty, positions[..., 0], cos, sin)
        tx = self._rotate_1d(tx, positions[..., 1], cos, sin)
        return torch.cat([ty, tx], dim=-1)
