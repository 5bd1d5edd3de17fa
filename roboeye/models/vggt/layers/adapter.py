"""Bottleneck adapter of the RoboEye matcher: ``scale * up(dropout(GELU(down(LN(x)))))``.

Paper: RoboEye (2025), after He et al., "Towards a Unified View of Parameter-Efficient
Transfer Learning". No internal residual; the caller adds the output. Keys:
``adapter_layer_norm``, ``down_proj``, ``up_proj``.

The published code applies dropout even in eval mode (functional dropout with its default
``training=True``), which makes inference stochastic. Here dropout follows ``self.training``
unless ``dropout_in_eval=True`` asks for the quirk explicitly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Adapter(nn.Module):
    def __init__(
        self,
        d_in: int,
        d_out: int | None = None,
        bottleneck: int = 64,
        scale: float = 0.6,
        dropout: float = 0.1,
        dropout_in_eval: bool = False,
        xavier_init: bool = True,
    ) -> None:
        super().__init__()
        self.xavier_init = xavier_init
        self.adapter_layer_norm = nn.LayerNorm(d_in)
        self.down_proj = nn.Linear(d_in, bottleneck)
        self.up_proj = nn.Linear(bottleneck, d_out or d_in)
        self.scale = scale
        self.dropout = dropout
        self.dropout_in_eval = dropout_in_eval
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Published init: xavier-uniform weights and zero biases inside the update-former (its
        ``initialize_weights`` pass), PyTorch's default Linear init for the tracker-level adapter."""
        self.adapter_layer_norm.reset_parameters()
        for lin in (self.down_proj, self.up_proj):
            if self.xavier_init:
                nn.init.xavier_uniform_(lin.weight)
                nn.init.zeros_(lin.bias)
            else:
                lin.reset_parameters()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.gelu(self.down_proj(self.adapter_layer_norm(x)))  # (..., bottleneck)
        h = F.dropout(h, p=self.dropout, training=self.training or self.dropout_in_eval)
        return self.up_proj(h) * self.scale  # (..., d_out)
