"""VGGT aggregator + track head as the RoboEye retrieval matcher (own implementation, no vendored code)."""

from .builder import build_matcher, config_for
from .checkpoint import checkpoint_filter_fn, load_adapters, load_vggt_weights, save_adapters
from .config import VGGTMatcherConfig, vggt_1b, vggt_tiny
from .model import MatcherOutput, VGGTMatcher
from .official_config import config_from_official

__all__ = [
    "MatcherOutput",
    "VGGTMatcher",
    "VGGTMatcherConfig",
    "build_matcher",
    "checkpoint_filter_fn",
    "config_from_official",
    "config_for",
    "load_adapters",
    "load_vggt_weights",
    "save_adapters",
    "vggt_1b",
    "vggt_tiny",
]
