"""The RoboEye VGGT retrieval matcher: VGGT aggregator + track head, query as frame 0.

Papers: VGGT (Wang et al., CVPR 2025, https://arxiv.org/abs/2503.11651); RoboEye (2025) for the
matcher (score = mean reference-frame confidence over the query's SIFT keypoints) and adapters.
The camera, depth and point heads of VGGT are not built; their checkpoint keys are ignored by name
(``checkpoint.py``).

Legend: B pairs, S = 2 frames (0 = query, 1 = reference), N keypoints, H = W = 518 at full size.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .aggregator import Aggregator
from .config import VGGTMatcherConfig
from .track_head import TrackHead


@dataclass
class MatcherOutput:
    """Outputs of ``VGGTMatcher.forward``.

    track: (B, S, N, 2) float, last-iteration point tracks in input pixels (x, y).
    track_iters: list of ``iters`` such tensors, one per tracker iteration.
    vis: (B, S, N) float in [0, 1], visibility.
    conf: (B, S, N) float in [0, 1], confidence.
    score: (B,) float in [0, 1], mean of ``conf[:, 1]`` over the N points (masked mean if a mask is given).
    """

    track: torch.Tensor
    track_iters: list[torch.Tensor]
    vis: torch.Tensor
    conf: torch.Tensor
    score: torch.Tensor


class VGGTMatcher(nn.Module):
    def __init__(self, cfg: VGGTMatcherConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.aggregator = Aggregator(cfg.aggregator)
        self.track_head = TrackHead(
            cfg.track_head,
            patch_size=cfg.aggregator.patch_size,
            adapter=cfg.adapters if cfg.adapters.enabled else None,
        )

    def adapter_parameters(self) -> dict[str, nn.Parameter]:
        """Name -> parameter of every adapter tensor (empty when adapters are off)."""
        return {n: p for n, p in self.named_parameters() if ".adapter." in f".{n}"}

    def forward(
        self, images: torch.Tensor, query_points: torch.Tensor, point_mask: torch.Tensor | None = None
    ) -> MatcherOutput:
        """Args:
        images: (B, S, 3, H, W) in [0, 1], frame 0 the query.
        query_points: (B, N, 2) pixel (x, y) in frame 0.
        point_mask: optional (B, N) bool, True for real points (for padded keypoint sets).
        """
        if query_points.dim() != 3 or query_points.shape[0] != images.shape[0]:
            raise ValueError(
                f"query_points must be (B={images.shape[0]}, N, 2), got {tuple(query_points.shape)}"
            )
        H, W = images.shape[-2:]
        tokens, psi = self.aggregator(images, layers=self.track_head.layers_used)
        coords, vis, conf, _ = self.track_head(tokens, (H, W), psi, query_points)
        if conf is None:
            raise ValueError("the matcher needs predict_conf=True")
        ref_conf = conf[:, 1]  # (B, N)
        if point_mask is None:
            score = ref_conf.mean(dim=1)
        else:
            m = point_mask.to(ref_conf.dtype)
            score = (ref_conf * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)
        return MatcherOutput(track=coords[-1], track_iters=coords, vis=vis, conf=conf, score=score)
