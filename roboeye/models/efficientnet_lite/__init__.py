"""EfficientNet-Lite as a retrieval feature extractor (own implementation, no vendored code)."""

from .checkpoint import LITE0_WEIGHTS, checkpoint_filter_fn, load_efficientnet_lite, package_weights
from .config import EfficientNetLiteConfig, StageConfig, efficientnet_lite0
from .model import EfficientNetLite, MBConvBlock, SamePadConv2d

__all__ = [
    "LITE0_WEIGHTS",
    "EfficientNetLite",
    "EfficientNetLiteConfig",
    "MBConvBlock",
    "SamePadConv2d",
    "StageConfig",
    "checkpoint_filter_fn",
    "efficientnet_lite0",
    "load_efficientnet_lite",
    "package_weights",
]
