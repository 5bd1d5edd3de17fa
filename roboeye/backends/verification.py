"""Geometric verification shared by the keypoint verifiers: MAGSAC++ homography inliers, their probability."""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from roboeye.backends.base import GeometricScorer, ReferenceData


def homography_inliers(src: np.ndarray, dst: np.ndarray, reprojection_px: float) -> tuple[int, np.ndarray]:
    """MAGSAC++ homography inliers of (M, 2) matched points: the count and the (M', 4) inlier pairs."""
    _, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, reprojection_px)
    if mask is None:
        return 0, np.zeros((0, 4), np.float32)
    keep = mask.ravel().astype(bool)
    return int(keep.sum()), np.hstack([src[keep], dst[keep]])


def inlier_probability(inliers: int, midpoint: float, scale: float) -> float:
    """A logistic curve: a chance alignment gives a handful of inliers, a true match tens to hundreds."""
    return float(1.0 / (1.0 + np.exp(-(inliers - midpoint) / scale)))


class InlierVerifier(GeometricScorer):
    """A scorer whose score is ``inlier_probability`` of a pair's homography inliers; ``self.cfg`` has
    ``inlier_midpoint`` and ``inlier_scale``."""

    cfg: Any

    @abstractmethod
    def inliers(self, query: Any, reference: ReferenceData) -> tuple[int, np.ndarray]:
        """Homography inliers of one pair: the count and the (M, 4) inlier point pairs."""

    def probability(self, inliers: int) -> float:
        return inlier_probability(inliers, self.cfg.inlier_midpoint, self.cfg.inlier_scale)

    def score(self, query: Any, references: Sequence[ReferenceData]) -> np.ndarray:
        return np.array([self.probability(self.inliers(query, ref)[0]) for ref in references], np.float32)
