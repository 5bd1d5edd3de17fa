"""Geometric verification shared by the keypoint verifiers: MAGSAC++ homography inliers, their probability."""

from __future__ import annotations

import cv2
import numpy as np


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
