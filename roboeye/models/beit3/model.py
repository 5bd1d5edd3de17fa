"""The retrieval model RoboEye uses (tower + pooling head) and the 3-view fusion head.

Legend: B batch, S views, P tokens (1 cls + patches), C channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .config import VARIANTS, Beit3Config
from .layers import VisionTower


@dataclass
class Beit3Output:
    """What ``Beit3Retrieval.forward`` returns.

    encoder_out: (B, P, C) float, tokens after the final ``layer_norm``; index 0 is [CLS].
    pooled: (B, C) float, the head output before normalisation (``vision_head([CLS])`` or
        ``fc_norm(mean(patches))``); this is what RoboEye's code compares by raw dot product.
    embedding: (B, C) float, ``pooled`` L2-normalised (unit rows).
    intermediates: ``vision_embed_out`` and ``layer{i}_in/_out``, each (B, P, C); empty unless requested.
    """

    encoder_out: torch.Tensor
    pooled: torch.Tensor
    embedding: torch.Tensor
    intermediates: dict[str, torch.Tensor] = field(default_factory=dict)


class Beit3Retrieval(nn.Module):
    """Vision tower + one pooling head. Attribute names follow the official retrieval checkpoints.

    ``vision_head`` (Linear, no bias) exists only for ``pooling="cls"``; ``fc_norm`` (LayerNorm) only for
    ``pooling="mean_patch"`` (RoboEye's single-view ``armbenchpick1`` model); the other is ``None``.
    """

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.beit3 = VisionTower(cfg)
        c = cfg.embed_dim
        self.vision_head = nn.Linear(c, c, bias=False) if cfg.pooling == "cls" else None
        self.fc_norm = nn.LayerNorm(c, eps=cfg.fc_norm_eps) if cfg.pooling == "mean_patch" else None
        self.init_weights()

    @property
    def dim(self) -> int:
        return self.cfg.embed_dim

    def init_weights(self) -> None:
        """Official-style init: trunc-normal(0.02) Linear/Conv weights, zero biases, unit LayerNorms.

        The tower is initialised before the heads, so a seed gives the same tower whatever the pooling.
        """
        for part in (self.beit3, self.vision_head, self.fc_norm):
            for m in part.modules() if part is not None else ():
                if isinstance(m, nn.Linear | nn.Conv2d):
                    nn.init.trunc_normal_(m.weight, std=0.02, a=-0.02, b=0.02)
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)
                elif isinstance(m, nn.LayerNorm):
                    nn.init.ones_(m.weight)
                    nn.init.zeros_(m.bias)
            if part is self.beit3:
                nn.init.zeros_(self.beit3.vision_embed.cls_token)
                nn.init.normal_(self.beit3.encoder.embed_positions.weight)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) normalised -> encoder_out (B, P, C)."""
        return self.beit3(images)[0]

    def pool(self, encoder_out: torch.Tensor) -> torch.Tensor:
        """encoder_out (B, P, C) -> pooled (B, C), before L2 normalisation."""
        if self.vision_head is not None:
            return self.vision_head(encoder_out[:, 0])
        assert self.fc_norm is not None
        return self.fc_norm(encoder_out[:, 1:].mean(dim=1))

    def forward(self, images: torch.Tensor, keep_intermediates: bool = False) -> Beit3Output:
        encoder_out, inter = self.beit3(images, keep_intermediates)  # (B, P, C)
        pooled = self.pool(encoder_out)  # (B, C)
        return Beit3Output(encoder_out, pooled, F.normalize(pooled, dim=-1), inter)


class Pooler(nn.Module):
    """LayerNorm -> Linear -> tanh on one token (unilm ``Pooler``)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps)
        self.dense = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dense(self.norm(x)))


class TwoLayerMLP(nn.Module):
    """LayerNorm -> Linear -> LayerNorm -> GELU -> Linear (unilm ``TwoLayerMLP``)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(in_dim, eps=eps)
        self.dense1 = nn.Linear(in_dim, hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim, eps=eps)
        self.dense2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense2(F.gelu(self.norm2(self.dense1(self.norm1(x)))))


class Beit3MultiViewHead(nn.Module):
    """RoboEye ``armbench3t1`` fusion: per-view poolers on [CLS], concatenation, then a two-layer MLP.

    Keys (top level of the RoboEye checkpoint): ``vision_pooler_{i}.{norm,dense}``,
    ``head.{norm1,dense1,norm2,dense2}`` and ``ref_vision_pooler.{norm,dense}`` for reference images.
    """

    def __init__(self, dim: int = 768, num_views: int = 3, eps: float = 1e-5) -> None:
        super().__init__()
        if num_views < 1:
            raise ValueError(f"num_views must be at least 1, got {num_views}")
        self.num_views = num_views
        for i in range(num_views):
            self.add_module(f"vision_pooler_{i}", Pooler(dim, eps))
        self.head = TwoLayerMLP(dim * num_views, dim * num_views, dim, eps)
        self.ref_vision_pooler = Pooler(dim, eps)

    def forward(self, cls_tokens: torch.Tensor) -> torch.Tensor:
        """cls_tokens (B, S, C) -> fused query vector (B, C), unnormalised."""
        if cls_tokens.ndim != 3 or cls_tokens.shape[1] != self.num_views:
            raise ValueError(
                f"expected [CLS] tokens of shape (B, {self.num_views}, C), got {tuple(cls_tokens.shape)}"
            )
        pooled = [getattr(self, f"vision_pooler_{i}")(cls_tokens[:, i]) for i in range(self.num_views)]
        return self.head(torch.cat(pooled, dim=-1))  # (B, S*C) -> (B, C)

    def forward_reference(self, cls_tokens: torch.Tensor) -> torch.Tensor:
        """cls_tokens (B, C) of reference images -> (B, C), unnormalised."""
        return self.ref_vision_pooler(cls_tokens)


def create_model(variant: str, seed: int | None = None, **overrides: Any) -> Beit3Retrieval:
    """Build a named variant; ``overrides`` replace config fields (``pooling``, ``img_size``, ...).

    ``seed`` makes the random init reproducible (used for the tiny test variant and benchmarks).
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown BEiT-3 variant {variant!r}; known: {sorted(VARIANTS)}")
    cfg = VARIANTS[variant]()
    cfg = replace(cfg, **overrides)
    if seed is None:
        return Beit3Retrieval(cfg)
    with torch.random.fork_rng(devices=[]):
        model = Beit3Retrieval(cfg)
        torch.manual_seed(seed)  # re-seed after construction so the tower does not depend on the heads
        model.init_weights()
    return model
