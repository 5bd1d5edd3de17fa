"""Multi-head self-attention with optional qk-norm and 2D RoPE.

Keys: ``qkv``, ``q_norm``, ``k_norm``, ``proj``.

Used by the DINOv2 blocks (no qk-norm, no RoPE) and the aggregator's frame/global blocks
(qk-norm over ``head_dim`` applied before RoPE). Attention is ``F.scaled_dot_product_attention``
with the default scale ``head_dim ** -0.5``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .rope import RotaryPositionEmbedding2D


class Attention(nn.Module):
    def __init__(
        self,
        dim: int,
        num_heads: int,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryPositionEmbedding2D | None = None,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, P, C = x.shape
        qkv = self.qkv(x).reshape(B, P, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each (B, heads, P, head_dim)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, P, head_dim)
        out = out.transpose(1, 2).reshape(B, P, C)  # (B, P, C)
        return self.proj(out)
