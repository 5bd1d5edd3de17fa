"""BEiT-3 configuration and the named variants (base, large, the seeded tiny test variant)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

Pooling = Literal["cls", "mean_patch"]


@dataclass(frozen=True)
class Beit3Config:
    """Hyper-parameters of the vision tower and its pooling head (defaults: BEiT-3 base, 224 px)."""

    # backbone
    img_size: int = 224  # square input side in pixels; the official loader resizes the position table to it
    patch_size: int = 16  # Conv2d kernel and stride of the patch embedding
    in_chans: int = 3  # RGB
    embed_dim: int = 768  # C, token width
    depth: int = 12  # number of encoder layers
    num_heads: int = 12  # attention heads; embed_dim must divide evenly
    ffn_dim: int = 3072  # FFN hidden width
    layernorm_eps: float = 1e-5  # every LayerNorm of the tower (torchscale EncoderConfig default)
    pos_offset: int = 2  # fairseq position offset: rows 0 and 1 of the table are never read
    drop_path_rate: float = 0.0  # stochastic depth, linear over layers; training only (RoboLLM recipe: 0.2)

    # head
    pooling: Pooling = "cls"  # "cls": vision_head([CLS]); "mean_patch": fc_norm(mean of patch tokens)
    fc_norm_eps: float = 1e-5  # eps of fc_norm (torch LayerNorm default, as unilm's heads use)

    def __post_init__(self) -> None:
        if self.pooling not in ("cls", "mean_patch"):
            raise ValueError(f"pooling must be 'cls' or 'mean_patch', got {self.pooling!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if self.img_size % self.patch_size:
            raise ValueError(
                f"img_size ({self.img_size}) must be divisible by patch_size ({self.patch_size})"
            )
        if self.depth < 1:
            raise ValueError(f"depth must be at least 1, got {self.depth}")

    @property
    def grid_size(self) -> int:
        """Patches per side."""
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size**2

    @property
    def pos_rows(self) -> int:
        """Rows of the position table: offset rows + cls + patches (199 for base at 224 px)."""
        return self.pos_offset + 1 + self.num_patches

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides: Any) -> Beit3Config:
        """Build from a recorded torchscale ``EncoderConfig`` dict (as stored in the parity fixtures).

        The mapping lives in ``official_config.py``: unknown keys and flags this re-implementation does
        not support are refused with the offending key and value.
        """
        from .official_config import beit3_kwargs_from_official  # the one reader of recorded configs

        return cls(**{**beit3_kwargs_from_official(cfg), **overrides})

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _base(**kw: Any) -> Beit3Config:
    return Beit3Config(**kw)


def _large(**kw: Any) -> Beit3Config:
    return Beit3Config(**{"embed_dim": 1024, "depth": 24, "num_heads": 16, "ffn_dim": 4096, **kw})


def _tiny(**kw: Any) -> Beit3Config:
    # The parity fixture's shape: 64 dims, 2 layers, 4 heads, FFN 128, 32 px (2x2 patches).
    return Beit3Config(**{"img_size": 32, "embed_dim": 64, "depth": 2, "num_heads": 4, "ffn_dim": 128, **kw})


VARIANTS: dict[str, Callable[..., Beit3Config]] = {
    "beit3_base_patch16_224": _base,
    "beit3_large_patch16_224": _large,
    "beit3_tiny_patch16_32": _tiny,  # seeded test variant, never a real checkpoint
}
