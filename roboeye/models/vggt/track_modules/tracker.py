"""Iterative point tracker of the VGGT track head (``BaseTrackerPredictor``).

Written from the documented behaviour of
``facebookresearch/vggt:vggt/heads/track_modules/base_track_predictor.py``; attribute names equal the
checkpoint keys under ``track_head.tracker.``.

Legend: B batch, S frames (frame 0 = query), N query points, F latent_dim, H/W feature-map size.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import AdapterConfig, TrackHeadConfig
from ..layers import Mlp
from .correlation import CorrBlock
from .embeddings import get_2d_embedding, get_2d_sincos_pos_embed
from .sampling import sample_features4d
from .update_former import EfficientUpdateFormer, make_adapter


class BaseTrackerPredictor(nn.Module):
    def __init__(self, cfg: TrackHeadConfig, adapter: AdapterConfig | None = None) -> None:
        super().__init__()
        F_ = cfg.features
        self.stride = cfg.stride
        self.latent_dim = F_
        self.max_scale = cfg.max_scale
        self.flows_emb_dim = F_ // 2
        self.transformer_dim = 3 * F_ + 4  # flow emb (F) + flows/max_scale x2 (4) + corr (F) + track feat (F)
        self.corr_fn_levels = cfg.corr_levels
        self.corr_radius = cfg.corr_radius
        self.corr_mlp = Mlp(cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2, cfg.hidden_size, F_)
        self.query_ref_token = nn.Parameter(torch.randn(1, 2, self.transformer_dim))
        self.updateformer = EfficientUpdateFormer(
            depth=cfg.depth,
            input_dim=self.transformer_dim,
            hidden_size=cfg.hidden_size,
            num_heads=cfg.num_heads,
            output_dim=F_ + 2,
            mlp_ratio=cfg.mlp_ratio,
            num_virtual_tracks=cfg.num_virtual_tracks,
            adapter=adapter,
        )
        self.fmap_norm = nn.LayerNorm(F_)
        self.ffeat_norm = nn.GroupNorm(1, F_)
        self.ffeat_updater = nn.Sequential(nn.Linear(F_, F_), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(F_, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(F_, 1)) if cfg.predict_conf else None
        self.adapter = make_adapter(adapter, F_, xavier_init=False)

    def forward(
        self, query_points: torch.Tensor, fmaps: torch.Tensor, iters: int = 4
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor | None]:
        """Track the query points through every frame.

        Args:
            query_points: (B, N, 2) pixel (x, y) in frame 0 of the input image.
            fmaps: (B, S, F, H, W) features at 1/stride resolution.
            iters: refinement iterations.

        Returns:
            coord_preds: ``iters`` tensors (B, S, N, 2) in input pixels; frame 0 equals the query.
            vis: (B, S, N) sigmoid visibility in [0, 1].
            conf: (B, S, N) sigmoid confidence in [0, 1], or None without ``conf_predictor``.
        """
        B, N, D = query_points.shape
        if D != 2:
            raise ValueError(f"query_points must be (B, N, 2), got {tuple(query_points.shape)}")
        _, S, F_, HH, WW = fmaps.shape
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)  # (B, S, F, H, W)
        q = query_points / float(self.stride)  # (B, N, 2) in feature-map pixels
        coords = q.reshape(B, 1, N, 2).repeat(1, S, 1, 1)  # (B, S, N, 2)
        track_feats = (
            sample_features4d(fmaps[:, 0], coords[:, 0]).unsqueeze(1).repeat(1, S, 1, 1)
        )  # (B,S,N,F)
        corr_fn = CorrBlock(fmaps, num_levels=self.corr_fn_levels, radius=self.corr_radius)
        pos_table = get_2d_sincos_pos_embed(self.transformer_dim, (HH, WW)).to(fmaps.device)  # (1, D, H, W)
        pos_emb = sample_features4d(pos_table.expand(B, -1, -1, -1), coords[:, 0])  # (B, N, D) float32
        pos_emb = pos_emb.reshape(B * N, 1, -1)  # (B*N, 1, D)
        qr = torch.cat(
            [self.query_ref_token[:, 0:1], self.query_ref_token[:, 1:2].expand(-1, S - 1, -1)], dim=1
        )  # (1, S, D)

        coord_preds = []
        for _ in range(iters):
            coords = coords.detach()
            fcorrs = corr_fn.corr_sample(track_feats, coords)  # (B, S, N, L*(2r+1)^2)
            fcorrs = self.corr_mlp(fcorrs.permute(0, 2, 1, 3).reshape(B * N, S, -1))  # (B*N, S, F)
            flows = (coords - coords[:, 0:1]).permute(0, 2, 1, 3).reshape(B * N, S, 2)  # (B*N, S, 2)
            flows_emb = get_2d_embedding(flows, self.flows_emb_dim)  # (B*N, S, F) float32
            flows_emb = torch.cat(
                [flows_emb.to(flows.dtype), flows / self.max_scale, flows / self.max_scale], dim=-1
            )  # (B*N, S, F+4)
            feats = track_feats.permute(0, 2, 1, 3).reshape(B * N, S, F_)  # (B*N, S, F)
            x = torch.cat([flows_emb, fcorrs.to(flows_emb.dtype), feats.to(flows_emb.dtype)], dim=2)
            x = x + pos_emb.to(x.dtype)
            x = x + qr.to(x.dtype)  # (B*N, S, D)
            delta = self.updateformer(x.reshape(B, N, S, -1)).reshape(B * N * S, -1)  # (B*N*S, F+2)
            d_coords, d_feats = delta[:, :2], delta[:, 2:]
            feats = feats.reshape(B * N * S, F_)
            new_feats = self.ffeat_updater(self.ffeat_norm(d_feats)) + feats
            if self.adapter is not None:
                new_feats = new_feats + self.adapter(d_feats)
            track_feats = new_feats.reshape(B, N, S, F_).permute(0, 2, 1, 3)  # (B, S, N, F)
            coords = coords + d_coords.reshape(B, N, S, 2).permute(0, 2, 1, 3)  # (B, S, N, 2)
            coords = torch.cat([q.unsqueeze(1).to(coords.dtype), coords[:, 1:]], dim=1)  # reset frame 0
            coord_preds.append(coords * self.stride)

        flat = track_feats.reshape(B * S * N, F_)
        vis = torch.sigmoid(self.vis_predictor(flat).reshape(B, S, N))
        conf = (
            torch.sigmoid(self.conf_predictor(flat).reshape(B, S, N))
            if self.conf_predictor is not None
            else None
        )
        return coord_preds, vis, conf
