"""VGGT aggregator: DINOv2 patch tokens, camera/register tokens, alternating frame and global attention.

Paper: "VGGT: Visual Geometry Grounded Transformer" (Wang et al., CVPR 2025),
https://arxiv.org/abs/2503.11651. Written from the documented behaviour of
``facebookresearch/vggt:vggt/models/aggregator.py`` (``Aggregator``,
``slice_expand_and_flatten``); attribute names equal the checkpoint keys under ``aggregator.``.

Legend: B batch, S frames per sample (frame 0 = query), P tokens per frame, C embed_dim.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from .config import AggregatorConfig
from .layers import Block, DinoVisionTransformer, RotaryPositionEmbedding2D, patch_positions

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)


def slice_expand_and_flatten(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """(1, 2, X, C) special token -> (B*S, X, C): index 0 for frame 0, index 1 for every other frame."""
    first = token[:, 0:1].expand(B, 1, *token.shape[2:])  # (B, 1, X, C)
    others = token[:, 1:2].expand(B, S - 1, *token.shape[2:])  # (B, S-1, X, C)
    return torch.cat([first, others], dim=1).reshape(B * S, *token.shape[2:])  # (B*S, X, C)


class Aggregator(nn.Module):
    """Alternating attention over frames (``frame_blocks``) and over the whole sample (``global_blocks``)."""

    def __init__(self, cfg: AggregatorConfig) -> None:
        super().__init__()
        d = cfg.dino
        self.patch_size = cfg.patch_size
        self.depth = cfg.depth
        self.patch_embed = DinoVisionTransformer(
            img_size=d.pretrain_img_size,
            patch_size=cfg.patch_size,
            embed_dim=d.embed_dim,
            depth=d.depth,
            num_heads=d.num_heads,
            mlp_ratio=d.mlp_ratio,
            num_register_tokens=d.num_register_tokens,
            init_values=d.init_values,
            norm_eps=d.norm_eps,
            interpolate_antialias=d.interpolate_antialias,
        )
        self.rope = RotaryPositionEmbedding2D(cfg.rope_freq) if cfg.rope_freq > 0 else None

        def make_block() -> Block:
            return Block(
                cfg.embed_dim,
                cfg.num_heads,
                cfg.mlp_ratio,
                qkv_bias=cfg.qkv_bias,
                proj_bias=cfg.proj_bias,
                ffn_bias=cfg.ffn_bias,
                init_values=cfg.init_values,
                norm_eps=cfg.norm_eps,
                qk_norm=cfg.qk_norm,
                rope=self.rope,
            )

        self.frame_blocks = nn.ModuleList([make_block() for _ in range(cfg.depth)])
        self.global_blocks = nn.ModuleList([make_block() for _ in range(cfg.depth)])
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, cfg.embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, cfg.num_register_tokens, cfg.embed_dim) * 1e-6)
        self.patch_start_idx = 1 + cfg.num_register_tokens
        # float32-rounded constants, not weights
        self.register_buffer("_resnet_mean", torch.zeros(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.ones(1, 1, 3, 1, 1), persistent=False)
        self.reset_buffers()

    def reset_buffers(self) -> None:
        """(Re)write the normalisation constants, e.g. after building on ``meta`` and ``to_empty``."""
        with torch.no_grad():
            dev = self._resnet_mean.device
            if dev.type == "meta":
                return
            self._resnet_mean.copy_(torch.tensor(_RESNET_MEAN, device=dev).view(1, 1, 3, 1, 1))
            self._resnet_std.copy_(torch.tensor(_RESNET_STD, device=dev).view(1, 1, 3, 1, 1))

    def forward(
        self, images: torch.Tensor, layers: Iterable[int] | None = None
    ) -> tuple[list[torch.Tensor | None], int]:
        """Run the aggregator, keeping only the requested layer outputs.

        Args:
            images: (B, S, 3, H, W) in [0, 1]; H and W multiples of ``patch_size``.
            layers: indices of the layers to return (default: all). Blocks after the last
                requested layer are not run.

        Returns:
            (outputs, patch_start_idx): ``outputs[i]`` is (B, S, P, 2C), ``cat(frame_i, global_i)``,
            for requested i and ``None`` otherwise; P = patch_start_idx + (H/14)(W/14).
        """
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, S, 3, H, W), got {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        wanted = set(range(self.depth)) if layers is None else set(layers)
        bad = sorted(i for i in wanted if not 0 <= i < self.depth)
        if bad:
            raise ValueError(f"layers {bad} out of range for aggregator depth {self.depth}")
        last = max(wanted) if wanted else -1

        x = (images - self._resnet_mean) / self._resnet_std  # (B, S, 3, H, W)
        patches = self.patch_embed(x.reshape(B * S, 3, H, W))  # (B*S, hw, C)
        C = patches.shape[-1]
        camera = slice_expand_and_flatten(self.camera_token, B, S).to(patches.dtype)  # (B*S, 1, C)
        register = slice_expand_and_flatten(self.register_token, B, S).to(patches.dtype)  # (B*S, R, C)
        tokens = torch.cat([camera, register, patches], dim=1)  # (B*S, P, C)
        P = tokens.shape[1]
        pos = None
        if self.rope is not None:
            pos = patch_positions(
                B * S, H // self.patch_size, W // self.patch_size, self.patch_start_idx, images.device
            )  # (B*S, P, 2)

        outputs: list[torch.Tensor | None] = [None] * self.depth
        for i in range(last + 1):
            tokens = self.frame_blocks[i](
                tokens.reshape(B * S, P, C), pos=None if pos is None else pos.reshape(B * S, P, 2)
            )
            frame_out = tokens.reshape(B, S, P, C)  # (B, S, P, C)
            tokens = self.global_blocks[i](
                tokens.reshape(B, S * P, C), pos=None if pos is None else pos.reshape(B, S * P, 2)
            )
            global_out = tokens.reshape(B, S, P, C)  # (B, S, P, C)
            if i in wanted:
                outputs[i] = torch.cat([frame_out, global_out], dim=-1)  # (B, S, P, 2C)
        return outputs, self.patch_start_idx
