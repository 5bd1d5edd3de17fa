"""VGGT track head: DPT feature extractor + iterative tracker (``TrackHead``).

Written from the documented behaviour of ``facebookresearch/vggt:vggt/heads/track_head.py``; attribute
names equal the checkpoint keys under ``track_head.``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .config import AdapterConfig, TrackHeadConfig
from .dpt import DPTFeatureExtractor
from .track_modules.tracker import BaseTrackerPredictor


class TrackHead(nn.Module):
    def __init__(
        self, cfg: TrackHeadConfig, patch_size: int = 14, adapter: AdapterConfig | None = None
    ) -> None:
        super().__init__()
        self.iters = cfg.iters
        self.feature_extractor = DPTFeatureExtractor(
            cfg.dim_in,
            patch_size=patch_size,
            features=cfg.features,
            out_channels=cfg.dpt_out_channels,
            intermediate_layer_idx=cfg.intermediate_layer_idx,
            down_ratio=cfg.down_ratio,  # feature maps at half resolution; the tracker's stride undoes it
        )
        self.tracker = BaseTrackerPredictor(cfg, adapter=adapter)

    @property
    def layers_used(self) -> tuple[int, ...]:
        """Aggregator layers this head reads."""
        return self.feature_extractor.intermediate_layer_idx

    def forward(
        self,
        aggregated_tokens_list: Sequence[torch.Tensor | None],
        image_hw: tuple[int, int],
        patch_start_idx: int,
        query_points: torch.Tensor,
        iters: int | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Track ``query_points`` (B, N, 2) of frame 0 through all frames.

        Returns (coord_preds: per iteration (B, S, N, 2), vis (B, S, N), conf (B, S, N),
        fmaps (B, S, F, H/2, W/2)).
        """
        fmaps = self.feature_extractor(aggregated_tokens_list, image_hw, patch_start_idx)
        coords, vis, conf = self.tracker(query_points, fmaps, iters=iters or self.iters)
        return coords, vis, conf, fmaps
