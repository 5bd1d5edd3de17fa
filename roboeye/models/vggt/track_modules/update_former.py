"""Update transformer of the tracker (``EfficientUpdateFormer``) and its attention blocks.

Written from the documented behaviour of ``facebookresearch/vggt:vggt/heads/track_modules/blocks.py``
(itself after CoTracker, Karaev et al. 2023). Attention is ``torch.nn.MultiheadAttention``
(batch_first, packed q/k/v) so the keys are ``attn.in_proj_weight`` etc. as in the checkpoint.

Quirk kept on purpose: both blocks take the residual on the *normalised* input,
``x = norm1(x); x = x + attn(x)``, then ``x = x + mlp(norm2(x))`` (+ the RoboEye adapter on x).

Legend: B batch, N tracks (points + virtual), T frames, C hidden size.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import AdapterConfig
from ..layers import Adapter, Mlp


def make_adapter(
    cfg: AdapterConfig | None, d_in: int, d_out: int | None = None, xavier_init: bool = True
) -> Adapter | None:
    """An ``Adapter`` when adapters are enabled, else None (the attribute then has no keys)."""
    if cfg is None or not cfg.enabled:
        return None
    return Adapter(
        d_in,
        d_out,
        bottleneck=cfg.bottleneck,
        scale=cfg.scale,
        dropout=cfg.dropout,
        dropout_in_eval=cfg.dropout_in_eval,
        xavier_init=xavier_init,
    )


class AttnBlock(nn.Module):
    def __init__(
        self, hidden_size: int, num_heads: int, mlp_ratio: float = 4.0, adapter: AdapterConfig | None = None
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size)
        self.norm2 = nn.LayerNorm(hidden_size)
        self.attn = nn.MultiheadAttention(hidden_size, num_heads, batch_first=True)
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio))
        self.adapter = make_adapter(adapter, hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x)
        x = x + self.attn(x, x, x, need_weights=False)[0]
        out = x + self.mlp(self.norm2(x))
        if self.adapter is not None:
            out = out + self.adapter(x)
        return out


class CrossAttnBlock(nn.Module):
    def __init__(
        self, hidden_size: int, num_heads: int, mlp_ratio: float = 4.0, adapter: AdapterConfig | None = None
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size)
        self.norm_context = nn.LayerNorm(hidden_size)
        self.norm2 = nn.LayerNorm(hidden_size)
        self.cross_attn = nn.MultiheadAttention(hidden_size, num_heads, batch_first=True)
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio))
        self.adapter = make_adapter(adapter, hidden_size)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x)
        context = self.norm_context(context)
        x = x + self.cross_attn(x, context, context, need_weights=False)[0]
        out = x + self.mlp(self.norm2(x))
        if self.adapter is not None:
            out = out + self.adapter(x)
        return out


class EfficientUpdateFormer(nn.Module):
    """Time attention over frames interleaved with space attention through learned virtual tracks."""

    def __init__(
        self,
        depth: int = 6,
        input_dim: int = 388,
        hidden_size: int = 384,
        num_heads: int = 8,
        output_dim: int = 130,
        mlp_ratio: float = 4.0,
        num_virtual_tracks: int = 64,
        adapter: AdapterConfig | None = None,
    ) -> None:
        super().__init__()
        self.num_virtual_tracks = num_virtual_tracks
        self.input_norm = nn.LayerNorm(input_dim)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden_size))  # (sic)
        self.time_blocks = nn.ModuleList(
            [AttnBlock(hidden_size, num_heads, mlp_ratio, adapter) for _ in range(depth)]
        )
        self.space_virtual_blocks = nn.ModuleList(
            [AttnBlock(hidden_size, num_heads, mlp_ratio, adapter) for _ in range(depth)]
        )
        self.space_point2virtual_blocks = nn.ModuleList(
            [CrossAttnBlock(hidden_size, num_heads, mlp_ratio, adapter) for _ in range(depth)]
        )
        self.space_virtual2point_blocks = nn.ModuleList(
            [CrossAttnBlock(hidden_size, num_heads, mlp_ratio, adapter) for _ in range(depth)]
        )
        self.adapter = make_adapter(adapter, hidden_size, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, T, input_dim) -> (B, N, T, output_dim)."""
        tokens = self.input_transform(self.input_norm(x))  # (B, N, T, C)
        init_tokens = tokens
        B, N_pts, T, C = tokens.shape
        virtual = self.virual_tracks.repeat(B, 1, T, 1).to(tokens.dtype)  # (B, V, T, C)
        tokens = torch.cat([tokens, virtual], dim=1)  # (B, N, T, C), N = N_pts + V
        N = tokens.shape[1]
        for i in range(len(self.time_blocks)):
            t = self.time_blocks[i](tokens.reshape(B * N, T, C))  # (B*N, T, C)
            space = t.reshape(B, N, T, C).permute(0, 2, 1, 3).reshape(B * T, N, C)  # (B*T, N, C)
            points, virt = space[:, :N_pts], space[:, N_pts:]
            virt = self.space_virtual2point_blocks[i](virt, points)
            virt = self.space_virtual_blocks[i](virt)
            points = self.space_point2virtual_blocks[i](points, virt)
            space = torch.cat([points, virt], dim=1)  # (B*T, N, C)
            tokens = space.reshape(B, T, N, C).permute(0, 2, 1, 3)  # (B, N, T, C)
        tokens = tokens[:, :N_pts] + init_tokens  # (B, N_pts, T, C)
        flow = self.flow_head(self.output_norm(tokens))  # (B, N_pts, T, output_dim)
        if self.adapter is not None:
            flow = flow + self.adapter(tokens)
        return flow
