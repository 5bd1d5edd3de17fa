"""Geometric verification shared by the keypoint verifiers: MAGSAC++ homography inliers, their probability."""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from roboeye.backends.base import GeometricScorer, ReferenceData


def homography_inliers(src: np.ndarray, dst: np.ndarray, reprojection_px: float) -> tuple[int, np.ndarray]:
    """MAGSAC++ homography inliers of (M, 2) matched points: the count and the (M', 4) inlier pairs
    (none for fewer than the 4 matches a homography needs)."""
    if len(src) < 4:
        return 0, np.zeros((0, 4), np.float32)
    _, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, reprojection_px)
    if mask is None:
        return 0, np.zeros((0, 4), np.float32)
    keep = mask.ravel().astype(bool)
    return int(keep.sum()), np.hstack([src[keep], dst[keep]])


def hull_area(points: np.ndarray) -> float:
    """Area of the convex hull of (N, 2) points (0 for fewer than 3)."""
    if len(points) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(np.ascontiguousarray(points, np.float32))))


def reference_coverage(inlier_points: np.ndarray, reference_points: np.ndarray) -> float:
    """The share of the reference's keypoint hull that its inliers' hull covers, in [0, 1].

    A whole item matched covers much of its catalog image; a brand mark or a logo shared
    with a neighbour on the shelf covers a corner of it.
    """
    whole = hull_area(reference_points)
    return min(1.0, hull_area(inlier_points) / whole) if whole > 0 else 0.0


def inlier_probability(inliers: float, midpoint: float, scale: float) -> float:
    """A logistic curve: a chance alignment gives a handful of inliers, a true match tens to hundreds."""
    return float(1.0 / (1.0 + np.exp(-(inliers - midpoint) / scale)))


class InlierVerifier(GeometricScorer):
    """A scorer whose score is ``inlier_probability`` of a pair's homography inliers, weighted by
    ``reference_coverage ** coverage_power`` (0: the count alone); ``self.cfg`` has ``inlier_midpoint``,
    ``inlier_scale`` and ``coverage_power``, and references carry their keypoints as ``points``."""

    cfg: Any

    @abstractmethod
    def inliers(self, query: Any, reference: ReferenceData) -> tuple[int, np.ndarray]:
        """Homography inliers of one pair: the count and the (M, 4) inlier point pairs."""

    @property
    @abstractmethod
    def frame_long_side(self) -> int:
        """The long side, px, that views are resized to before their keypoints are found."""

    def item_outline(
        self, query: Any, reference: ReferenceData, view_size: tuple[int, int]
    ) -> np.ndarray | None:
        """The hull of the reference's keypoints carried into the view by the homography of the
        pair's inliers, once there are enough of them for a match at even odds (``inlier_midpoint``)."""
        count, pairs = self.inliers(query, reference)
        if count < max(4, self.cfg.inlier_midpoint):
            return None
        homography, _ = cv2.findHomography(pairs[:, 2:], pairs[:, :2], 0)  # reference -> query frame
        if homography is None:
            return None
        hull = cv2.convexHull(np.ascontiguousarray(self.reference_points(reference), np.float32))
        outline = cv2.perspectiveTransform(hull.reshape(-1, 1, 2).astype(np.float32), homography)
        return outline.reshape(-1, 2) * (max(view_size) / self.frame_long_side)

    def probability(self, inliers: float) -> float:
        return inlier_probability(inliers, self.cfg.inlier_midpoint, self.cfg.inlier_scale)

    def reference_points(self, reference: ReferenceData) -> np.ndarray:
        """The reference's (N, 2) keypoints, in the frame of the inlier pairs' reference side."""
        return np.asarray(reference.arrays["points"], np.float32)

    def weighted_inliers(self, query: Any, reference: ReferenceData) -> float:
        count, pairs = self.inliers(query, reference)
        if not count or not self.cfg.coverage_power:
            return float(count)
        coverage = reference_coverage(pairs[:, 2:], self.reference_points(reference))
        return count * coverage**self.cfg.coverage_power

    def score(self, query: Any, references: Sequence[ReferenceData]) -> np.ndarray:
        weighted = [self.weighted_inliers(query, ref) for ref in references]
        return np.array([self.probability(n) for n in weighted], np.float32)
