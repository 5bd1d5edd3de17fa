"""DINOv2 ViT with register tokens, as the VGGT aggregator uses it for patch embedding.

Paper: "Vision Transformers Need Registers" (Darcet et al., 2023), "DINOv2" (Oquab et al., 2023).
Written from the documented behaviour of ``facebookresearch/vggt:vggt/layers/vision_transformer.py``
(``DinoVisionTransformer`` with ``block_chunks=0``, ``interpolate_offset=0``,
``interpolate_antialias=True``); attribute names equal the checkpoint keys under
``aggregator.patch_embed.``. Only ``x_norm_patchtokens`` is computed.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .block import Block
from .patch_embed import PatchEmbed


class DinoVisionTransformer(nn.Module):
    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        init_values: float = 1.0,
        norm_eps: float = 1e-6,
        interpolate_antialias: bool = True,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        self.interpolate_antialias = interpolate_antialias
        grid = img_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) if num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # DINO pre-training only; unused here
        self.mask_token.requires_grad_(False)
        self.blocks = nn.ModuleList(
            [
                Block(embed_dim, num_heads, mlp_ratio, init_values=init_values, norm_eps=norm_eps)
                for _ in range(depth)
            ]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=norm_eps)

    def interpolate_pos_encoding(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """Pos embed for an (h, w) patch grid: (1, 1 + h*w, C).

        Interpolated (in float32) unless the grid is square and equal to the stored one.
        """
        n = self.pos_embed.shape[1] - 1
        m = int(math.sqrt(n))
        if m * m != n:
            raise ValueError(f"pos_embed has {n} patch rows, not a square grid")
        if h * w == n and h == w:
            return self.pos_embed
        pos = self.pos_embed.float()
        cls_pos = pos[:, :1]  # (1, 1, C)
        grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)  # (1, C, M, M)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=self.interpolate_antialias)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)  # (1, h*w, C)
        return torch.cat([cls_pos, grid], dim=1).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, H, W), normalised -> x_norm_patchtokens (B, h*w, C)."""
        B, _, H, W = x.shape
        tokens = self.patch_embed(x)  # (B, h*w, C)
        tokens = torch.cat([self.cls_token.expand(B, -1, -1).to(tokens.dtype), tokens], dim=1)  # (B, 1+hw, C)
        tokens = tokens + self.interpolate_pos_encoding(
            H // self.patch_size, W // self.patch_size, tokens.dtype
        )
        if self.register_tokens is not None:
            regs = self.register_tokens.expand(B, -1, -1).to(tokens.dtype)
            tokens = torch.cat([tokens[:, :1], regs, tokens[:, 1:]], dim=1)  # (B, 1+R+hw, C)
        for blk in self.blocks:
            tokens = blk(tokens)
        tokens = self.norm(tokens)
        return tokens[:, 1 + self.num_register_tokens :]  # (B, h*w, C)
