"""Default geometric backend: SIFT matches, Lowe's ratio test, MAGSAC++ homography inliers.

The inlier count, weighted by how much of the reference its inliers cover, is
turned into a match probability by a logistic curve; a chance alignment of
unrelated images gives a handful of inliers, a true match tens to hundreds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import faiss
import numpy as np

from roboeye.backends.base import (
    ReferenceData,
    check_option_types,
    check_options,
    dataclass_option_names,
)
from roboeye.backends.sift_features import (
    SiftSettings,
    detect_sift,
    root_sift,
    sift_layout,
    with_sift_settings,
)
from roboeye.backends.verification import InlierVerifier, homography_inliers
from roboeye.errors import OptionError
from roboeye.local_features import FeatureLayout, LocalFeatures


@dataclass(frozen=True)
class SiftRansacConfig:
    sift: SiftSettings = SiftSettings()
    ratio: float = 0.8  # Lowe's ratio test
    min_matches: int = 8  # fewer tentative matches: score 0 without running RANSAC
    reprojection_px: float = 6.0  # RANSAC threshold in the resized frame
    # calibration: p = sigmoid((inliers - inlier_midpoint) / inlier_scale)
    inlier_midpoint: float = 15.0
    inlier_scale: float = 4.0
    # the count is weighted by coverage ** coverage_power (verification.reference_coverage): photos in
    # a shop or a tote show neighbours that share a brand mark with the wrong item; 0: the count alone
    coverage_power: float = 0.5

    def __post_init__(self) -> None:
        check_option_types("sift_ransac", self)
        if self.coverage_power < 0:
            raise OptionError(f"sift_ransac coverage_power must be >= 0, got {self.coverage_power}")
        if not 0 < self.ratio <= 1 or self.inlier_scale <= 0:
            raise OptionError(
                f"sift_ransac ratio must be in (0, 1] (got {self.ratio}) and inlier_scale > 0 (got "
                f"{self.inlier_scale})"
            )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> SiftRansacConfig:
        return cls(**with_sift_settings(values))


@dataclass
class PreparedQuery:
    points: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, 128) float32 RootSIFT


class SiftRansacScorer(InlierVerifier):
    backend_id = "sift_ransac"
    gains_from_batches = True  # as rootsift_vlad's, from ``python -m bench.run --only batching``

    def __init__(self, config: SiftRansacConfig | None = None) -> None:
        self.cfg = config or SiftRansacConfig()

    def precompute_reference(self, image: np.ndarray) -> dict[str, np.ndarray]:
        points, descriptors = detect_sift(image, self.cfg.sift)
        return {"points": points, "descriptors": descriptors}

    def prepare_query(self, image: np.ndarray) -> PreparedQuery:
        points, descriptors = detect_sift(image, self.cfg.sift)
        return PreparedQuery(points, root_sift(descriptors))

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return dataclass_option_names(SiftRansacConfig)

    @property
    def feature_layout(self) -> FeatureLayout:
        return sift_layout(self.cfg.sift)

    def prepare_features(self, features: LocalFeatures) -> PreparedQuery:
        return PreparedQuery(features.points, root_sift(features.descriptors))

    @property
    def frame_long_side(self) -> int:
        return self.cfg.sift.long_side

    def inliers(self, query: PreparedQuery, reference: ReferenceData) -> tuple[int, np.ndarray]:
        """Homography inliers between a query and one reference; also returns the (M, 4) inlier pairs."""
        ref_points = reference.arrays["points"]
        ref_descriptors = root_sift(reference.arrays["descriptors"])
        none = np.zeros((0, 4), np.float32)
        if len(query.descriptors) < 2 or len(ref_descriptors) < 2:
            return 0, none
        # the two nearest reference descriptors of each query descriptor; FAISS's brute force runs as one
        # matrix product, several times faster than OpenCV's BFMatcher for the same neighbours
        distances, neighbours = faiss.knn(query.descriptors, ref_descriptors, 2)  # squared L2
        good = np.flatnonzero(distances[:, 0] < self.cfg.ratio**2 * distances[:, 1])  # Lowe's ratio test
        if len(good) < self.cfg.min_matches:
            return 0, none
        matched = ref_points[neighbours[good, 0]]
        return homography_inliers(query.points[good], matched, self.cfg.reprojection_px)

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> SiftRansacScorer:
        return cls(SiftRansacConfig.from_dict(check_options(cls.backend_id, cls.option_names(), options)))

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> SiftRansacScorer:
        """From a bundle's recorded ``config()``: one recorded before ``coverage_power`` existed was
        calibrated on the inlier count alone, and keeps it."""
        return cls(SiftRansacConfig.from_dict({"coverage_power": 0.0, **config}))

    def config(self) -> dict[str, Any]:
        return asdict(self.cfg)
