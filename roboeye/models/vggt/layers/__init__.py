"""Building blocks of the VGGT matcher, one concept per file."""

from .adapter import Adapter
from .attention import Attention
from .block import Block
from .dinov2 import DinoVisionTransformer
from .layer_scale import LayerScale
from .mlp import Mlp
from .patch_embed import PatchEmbed
from .rope import RotaryPositionEmbedding2D, patch_positions

__all__ = [
    "Adapter",
    "Attention",
    "Block",
    "DinoVisionTransformer",
    "LayerScale",
    "Mlp",
    "PatchEmbed",
    "RotaryPositionEmbedding2D",
    "patch_positions",
]
