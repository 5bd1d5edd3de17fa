"""EfficientNet-Lite as a retrieval feature extractor (own implementation, no vendored code)."""

from .checkpoint import LITE0_WEIGHTS, checkpoint_filter_fn, load_efficientnet_lite, package_weights
from .config import EfficientNetLiteConfig, StageConfig, efficientnet_lite0
from .model import EfficientNetLite, MBConvBlock, SamePadConv2d
from .preprocess import INPUT_MEAN, INPUT_STD, preprocess

__all__ = [
    "LITE0_WEIGHTS",
    "INPUT_MEAN",
    "INPUT_STD",
    "EfficientNetLite",
    "EfficientNetLiteConfig",
    "MBConvBlock",
    "SamePadConv2d",
    "StageConfig",
    "checkpoint_filter_fn",
    "efficientnet_lite0",
    "load_efficientnet_lite",
    "package_weights",
    "preprocess",
]
