"""SIFT keypoints and RootSIFT descriptors, shared by the default 2D descriptor and the default verifier."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

from roboeye.backends.base import check_option_types
from roboeye.errors import OptionError
from roboeye.images import resize_long_side
from roboeye.local_features import FeatureLayout, LocalFeatures


@dataclass(frozen=True)
class SiftSettings:
    long_side: int = 480  # images are resized to this long side before detection
    max_keypoints: int = 1000
    contrast_threshold: float = 0.02  # below OpenCV's 0.04: packaging is low-contrast print

    def __post_init__(self) -> None:
        check_option_types("SIFT", self)
        if self.long_side < 32 or self.max_keypoints < 1 or self.contrast_threshold < 0:
            raise OptionError(
                f"SIFT long_side ({self.long_side}) must be >= 32, max_keypoints ({self.max_keypoints}) "
                f">= 1 and contrast_threshold ({self.contrast_threshold}) >= 0"
            )


def with_sift_settings(values: dict[str, Any]) -> dict[str, Any]:
    """A recorded backend config with its nested ``sift`` dict turned back into SiftSettings."""
    sift = values.get("sift", {})
    if not isinstance(sift, dict):
        raise OptionError(f"the sift option must be a mapping of SIFT settings, got {sift!r}")
    known = {f.name for f in fields(SiftSettings)}
    unknown = sorted(set(sift) - known)
    if unknown:
        raise OptionError(f"SIFT has no setting {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return {**values, "sift": SiftSettings(**sift)}


def detect_sift(rgb: np.ndarray, settings: SiftSettings) -> tuple[np.ndarray, np.ndarray]:
    """Detect SIFT on a resized grey image.

    Returns keypoints (N, 2) float32 as (x, y) in the resized frame and raw SIFT
    descriptors (N, 128) uint8 (OpenCV's values are integers in [0, 255]).
    """
    grey = cv2.cvtColor(resize_long_side(rgb, settings.long_side), cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=settings.max_keypoints, contrastThreshold=settings.contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    points = np.array([kp.pt for kp in keypoints], dtype=np.float32)  # (N, 2)
    return points[: settings.max_keypoints], np.clip(descriptors, 0, 255).astype(np.uint8)[
        : settings.max_keypoints
    ]


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic and Zisserman 2012): L1-normalise, then square root; rows have unit L2 norm."""
    d = descriptors.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-7)
    return np.sqrt(d)


def sift_layout(settings: SiftSettings) -> FeatureLayout:
    """How features ``detect_sift`` gives with ``settings`` travel: raw SIFT descriptors, 128 uint8 each."""
    return FeatureLayout(extractor_id(settings), 128, "u1", settings.max_keypoints)


def extractor_id(settings: SiftSettings) -> str:
    """The name under which features of ``settings`` travel: equal names, interchangeable features."""
    return "sift:" + json.dumps(asdict(settings), sort_keys=True)


def extract(rgb: np.ndarray, settings: SiftSettings) -> LocalFeatures:
    return LocalFeatures(sift_layout(settings), *detect_sift(rgb, settings))
