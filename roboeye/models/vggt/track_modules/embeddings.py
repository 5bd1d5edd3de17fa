"""Sin/cos embeddings of the tracker: flow embedding and the 2D positional table.

Both keep the official float32 islands: ``get_2d_embedding`` writes into float32 buffers and
``get_2d_sincos_pos_embed`` is computed in float64 and returned as float32.
"""

from __future__ import annotations

import torch


def get_2d_embedding(xy: torch.Tensor, C: int) -> torch.Tensor:
    """(B, N, 2) -> (B, N, 2C): per axis, interleaved sin/cos at linear frequencies ``k * 1000 / C``.

    k = 0, 2, ..., C-2; layout ``[pe_x, pe_y]``; the result is float32 whatever the input dtype.
    """
    B, N, D = xy.shape
    if D != 2:
        raise ValueError(f"expected (B, N, 2) coordinates, got {tuple(xy.shape)}")
    div_term = (torch.arange(0, C, 2, device=xy.device, dtype=torch.float32) * (1000.0 / C)).reshape(1, 1, -1)
    out = []
    for axis in (0, 1):
        arg = xy[:, :, axis : axis + 1] * div_term  # (B, N, C/2)
        pe = torch.zeros(B, N, C, device=xy.device, dtype=torch.float32)
        pe[:, :, 0::2] = torch.sin(arg)
        pe[:, :, 1::2] = torch.cos(arg)
        out.append(pe)
    return torch.cat(out, dim=2)  # (B, N, 2C) float32


def _sincos_1d(dim: int, pos: torch.Tensor) -> torch.Tensor:
    """pos (M,) float64 -> (M, dim) ``[sin | cos]`` with ``omega_k = 1 / 10000^(k / (dim/2))``."""
    omega = torch.arange(dim // 2, dtype=torch.float64)
    omega /= dim / 2.0
    omega = 1.0 / 10000**omega  # (dim/2,)
    out = torch.outer(pos, omega)  # (M, dim/2)
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)  # (M, dim)


def get_2d_sincos_pos_embed(embed_dim: int, grid_size: tuple[int, int]) -> torch.Tensor:
    """(1, embed_dim, H, W) float32 table: first half encodes x, second half encodes y."""
    if embed_dim % 4:
        raise ValueError(f"embed_dim ({embed_dim}) must be divisible by 4")
    H, W = grid_size
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )  # (H, W) each
    emb_x = _sincos_1d(embed_dim // 2, xs.reshape(-1))  # (H*W, D/2)
    emb_y = _sincos_1d(embed_dim // 2, ys.reshape(-1))
    emb = torch.cat([emb_x, emb_y], dim=1).float()  # (H*W, D)
    return emb.reshape(1, H, W, embed_dim).permute(0, 3, 1, 2)  # (1, D, H, W)
