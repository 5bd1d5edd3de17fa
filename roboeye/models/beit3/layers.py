"""The vision tower's building blocks: patch embedding, sub-LN attention and FFN, encoder.

Legend: B batch, P tokens (1 cls + patches), C channels, H/W pixels, N patches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import Beit3Config


class DropPath(nn.Module):
    """Per-sample stochastic depth; identity in eval mode or at rate 0."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class VisionEmbed(nn.Module):
    """Patch convolution plus a learned [CLS] token; checkpoint prefix ``beit3.vision_embed``."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.img_size = cfg.img_size
        self.proj = nn.Conv2d(cfg.in_chans, cfg.embed_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W), already normalised -> tokens (B, P, C) = [cls; patches (row-major)]."""
        if images.ndim != 4 or images.shape[1] != self.proj.in_channels:
            raise ValueError(
                f"expected images of shape (B, {self.proj.in_channels}, H, W), got {tuple(images.shape)}"
            )
        h, w = images.shape[-2:]
        if (h, w) != (self.img_size, self.img_size):
            raise ValueError(f"expected {self.img_size}x{self.img_size} input, got {h}x{w}")
        x = self.proj(images).flatten(2).transpose(1, 2)  # (B, N, C)
        cls = self.cls_token.expand(x.shape[0], -1, -1)  # (B, 1, C)
        return torch.cat([cls, x], dim=1)  # (B, P, C)


class SelfAttention(nn.Module):
    """Multi-head self-attention with sub-LN (``inner_attn_ln``) before the output projection."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.num_heads = cfg.num_heads
        self.head_dim = c // cfg.num_heads
        self.q_proj = nn.Linear(c, c)
        self.k_proj = nn.Linear(c, c)
        self.v_proj = nn.Linear(c, c)
        self.out_proj = nn.Linear(c, c)
        self.inner_attn_ln = nn.LayerNorm(c, eps=cfg.layernorm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        b, p, c = x.shape

        def heads(t: torch.Tensor) -> torch.Tensor:
            return t.view(b, p, self.num_heads, self.head_dim).transpose(1, 2)  # (B, heads, P, C/heads)

        q, k, v = heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        if x.dtype == torch.float32:
            attn = F.scaled_dot_product_attention(q, k, v)  # scale head_dim^-0.5, as the official q scaling
        else:
            # Half precision: the official softmax runs in float32; keep that island.
            weights = (q * self.head_dim**-0.5) @ k.transpose(-2, -1)  # (B, heads, P, P)
            attn = weights.softmax(dim=-1, dtype=torch.float32).type_as(v) @ v
        attn = attn.transpose(1, 2).reshape(b, p, c)  # (B, P, C)
        return self.out_proj(self.inner_attn_ln(attn))


class FeedForward(nn.Module):
    """fc1 -> GELU (in float32) -> sub-LN ``ffn_layernorm`` -> fc2."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.embed_dim, cfg.ffn_dim)
        self.fc2 = nn.Linear(cfg.ffn_dim, cfg.embed_dim)
        self.ffn_layernorm = nn.LayerNorm(cfg.ffn_dim, eps=cfg.layernorm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        h = self.fc1(x)  # (B, P, ffn_dim)
        h = F.gelu(h.float()).type_as(h)
        return self.fc2(self.ffn_layernorm(h))


class EncoderLayer(nn.Module):
    """Pre-norm block: ``x + attn(LN x)`` then ``x + ffn(LN x)``."""

    def __init__(self, cfg: Beit3Config, drop_path: float = 0.0) -> None:
        super().__init__()
        self.self_attn_layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)
        self.self_attn = SelfAttention(cfg)
        self.final_layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)
        self.ffn = FeedForward(cfg)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        x = x + self.drop_path(self.self_attn(self.self_attn_layer_norm(x)))
        return x + self.drop_path(self.ffn(self.final_layer_norm(x)))


class Encoder(nn.Module):
    """Position table, layers and the output LayerNorm; checkpoint prefix ``beit3.encoder``."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.pos_offset = cfg.pos_offset
        self.embed_positions = nn.Embedding(cfg.pos_rows, cfg.embed_dim)
        # linear stochastic-depth schedule, computed in Python so construction works on the meta device
        rates = [cfg.drop_path_rate * i / max(cfg.depth - 1, 1) for i in range(cfg.depth)]
        self.layers = nn.ModuleList(EncoderLayer(cfg, rate) for rate in rates)
        self.layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)

    def forward(
        self, tokens: torch.Tensor, keep_intermediates: bool = False
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """tokens (B, P, C) -> encoder_out (B, P, C) and, if asked, ``layer{i}_in/_out`` (B, P, C) each."""
        p = tokens.shape[1]
        if p + self.pos_offset > self.embed_positions.num_embeddings:
            raise ValueError(
                f"{p} tokens need {p + self.pos_offset} position rows, table has "
                f"{self.embed_positions.num_embeddings}"
            )
        pos = self.embed_positions.weight[self.pos_offset : self.pos_offset + p]  # (P, C), fairseq offset
        x = tokens + pos.to(tokens.dtype)  # (B, P, C)
        inter: dict[str, torch.Tensor] = {}
        for i, layer in enumerate(self.layers):
            if keep_intermediates:
                inter[f"layer{i}_in"] = x
            x = layer(x)
            if keep_intermediates:
                inter[f"layer{i}_out"] = x
        return self.layer_norm(x), inter


class VisionTower(nn.Module):
    """The ``beit3`` sub-module: vision embedding and encoder, expert A only."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.vision_embed = VisionEmbed(cfg)
        self.encoder = Encoder(cfg)

    def forward(
        self, images: torch.Tensor, keep_intermediates: bool = False
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        tokens = self.vision_embed(images)  # (B, P, C)
        out, inter = self.encoder(tokens, keep_intermediates)
        if keep_intermediates:
            inter["vision_embed_out"] = tokens
        return out, inter
