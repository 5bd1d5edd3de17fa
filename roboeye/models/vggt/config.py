"""Configuration of the VGGT retrieval matcher: aggregator, track head and adapters.

Field names follow the official constructor arguments of ``facebookresearch/vggt``
(``Aggregator``, ``TrackHead``, ``DPTHead``, ``BaseTrackerPredictor``,
``EfficientUpdateFormer``) so a config reads like the official call. Two named
variants: ``vggt_1b()`` (the released VGGT-1B ``model.pt``) and ``vggt_tiny()`` (the
seeded structure of ``shared/fixtures/vggt_tiny.pt``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class DinoConfig:
    """DINOv2 ViT with registers used as the aggregator's patch embedding."""

    embed_dim: int = 1024  # ViT-L width
    depth: int = 24  # number of DINO blocks
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4  # DINO's own registers (discarded after the blocks)
    pretrain_img_size: int = 518  # pos_embed is (1, 1 + (pretrain_img_size/patch)^2, C)
    init_values: float = 1.0  # LayerScale init, as the aggregator builds it
    norm_eps: float = 1e-6  # DINOv2 LayerNorm eps (unlike the aggregator's 1e-5)
    interpolate_antialias: bool = True  # bicubic pos-embed interpolation with antialias


@dataclass
class AggregatorConfig:
    """Alternating frame/global attention over DINO patch tokens."""

    # backbone
    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24  # frame blocks = global blocks = depth (aa_block_size 1)
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4  # aggregator register tokens (patch_start_idx = 1 + this)
    # attention
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True  # LayerNorm over head_dim on q and k, before RoPE
    rope_freq: float = 100.0  # 2D RoPE base; <= 0 disables RoPE
    init_values: float = 0.01  # LayerScale init
    norm_eps: float = 1e-5
    dino: DinoConfig = field(default_factory=DinoConfig)


@dataclass
class TrackHeadConfig:
    """DPT feature extractor plus the iterative tracker (``BaseTrackerPredictor``)."""

    # DPT feature extractor
    dim_in: int = 2048  # 2 * aggregator embed_dim
    features: int = 128  # DPT fusion width = tracker latent_dim
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)  # aggregator layers read
    down_ratio: int = 2  # feature maps at H/2, W/2
    # tracker
    iters: int = 4
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    depth: int = 6  # update-former time blocks (and space blocks)
    max_scale: int = 518  # flows are also fed as flow / max_scale
    num_heads: int = 8
    num_virtual_tracks: int = 64
    mlp_ratio: float = 4.0
    predict_conf: bool = True


@dataclass
class AdapterConfig:
    """Bottleneck adapters of the RoboEye matcher (26 in the tracker)."""

    enabled: bool = False  # off: every adapter attribute is None and keys equal the official ones
    bottleneck: int = 64
    scale: float = 0.6
    dropout: float = 0.1
    dropout_in_eval: bool = False  # the published code's quirk (functional dropout always on); keep False


@dataclass
class VGGTMatcherConfig:
    """Everything needed to build ``VGGTMatcher``."""

    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    track_head: TrackHeadConfig = field(default_factory=TrackHeadConfig)
    adapters: AdapterConfig = field(default_factory=AdapterConfig)

    def __post_init__(self) -> None:
        agg, th = self.aggregator, self.track_head
        if th.dim_in != 2 * agg.embed_dim:
            raise ValueError(
                f"track_head.dim_in ({th.dim_in}) must be 2 * aggregator.embed_dim ({agg.embed_dim})"
            )
        bad = [i for i in th.intermediate_layer_idx if not 0 <= i < agg.depth]
        if bad:
            raise ValueError(
                f"intermediate_layer_idx {list(th.intermediate_layer_idx)} out of range for "
                f"aggregator depth {agg.depth}"
            )
        if agg.embed_dim % agg.num_heads:
            raise ValueError(f"embed_dim ({agg.embed_dim}) must be divisible by num_heads ({agg.num_heads})")
        if (agg.embed_dim // agg.num_heads) % 4 and agg.rope_freq > 0:
            raise ValueError(
                f"head_dim ({agg.embed_dim // agg.num_heads}) must be divisible by 4 for 2D RoPE"
            )
        if agg.dino.embed_dim != agg.embed_dim:
            raise ValueError(f"dino.embed_dim ({agg.dino.embed_dim}) must equal embed_dim ({agg.embed_dim})")
        if th.hidden_size % th.num_heads:
            raise ValueError(
                f"hidden_size ({th.hidden_size}) must be divisible by num_heads ({th.num_heads})"
            )
        if th.features % 4:
            raise ValueError(f"features ({th.features}) must be divisible by 4 (flow embedding)")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VGGTMatcherConfig:
        agg = dict(d["aggregator"])
        agg["dino"] = DinoConfig(**agg["dino"])
        th = dict(d["track_head"])
        th["dpt_out_channels"] = tuple(th["dpt_out_channels"])
        th["intermediate_layer_idx"] = tuple(th["intermediate_layer_idx"])
        return cls(
            aggregator=AggregatorConfig(**agg),
            track_head=TrackHeadConfig(**th),
            adapters=AdapterConfig(**d.get("adapters", {})),
        )


def vggt_1b(adapters: bool = False) -> VGGTMatcherConfig:
    """The released VGGT-1B (``facebook/VGGT-1B`` ``model.pt``): aggregator and track head."""
    return VGGTMatcherConfig(adapters=AdapterConfig(enabled=adapters))


def vggt_tiny(adapters: bool = False) -> VGGTMatcherConfig:
    """The seeded tiny structure of ``shared/fixtures/vggt_tiny.pt`` (README section 2.2)."""
    return VGGTMatcherConfig(
        aggregator=AggregatorConfig(
            img_size=70,
            embed_dim=128,
            depth=4,
            num_heads=4,
            dino=DinoConfig(embed_dim=128, depth=2, num_heads=4, pretrain_img_size=70),
        ),
        track_head=TrackHeadConfig(
            dim_in=256,
            features=32,
            dpt_out_channels=(16, 32, 64, 64),
            intermediate_layer_idx=(0, 1, 2, 3),
            corr_levels=4,
            hidden_size=32,
        ),
        adapters=AdapterConfig(enabled=adapters),
    )


VARIANTS = {"vggt_1b": vggt_1b, "vggt_tiny": vggt_tiny}
