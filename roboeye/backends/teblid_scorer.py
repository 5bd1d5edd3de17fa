"""Geometric backend ``teblid``: ORB (or SIFT) keypoints, TEBLID binary descriptors, Hamming nearest
neighbours with Lowe's ratio test, MAGSAC++ homography inliers.

TEBLID (Suárez et al., "Revisiting Binary Local Image Description for Resource Limited Devices",
IEEE RA-L 2021) is a learned binary descriptor compiled into OpenCV's contrib build
(``cv2.xfeatures2d.TEBLID_create``, package ``opencv-contrib-python-headless``): no weight file,
nothing downloaded. Per reference (``precompute_reference``, at index time) and per query view
(``prepare_query``, once, reused for all K pairs): keypoints and descriptors on the grey image resized
to ``long_side``. Per pair (``score``): brute-force Hamming 2-NN (FAISS), the ratio test, MAGSAC++;
the inlier count, weighted by the reference coverage, becomes a probability as in ``sift_ransac``
(``verification.InlierVerifier``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import cv2
import faiss
import numpy as np

from roboeye.backends.base import (
    ReferenceData,
    check_option_types,
    check_options,
    dataclass_option_names,
)
from roboeye.backends.sift_features import SiftSettings
from roboeye.backends.verification import InlierVerifier, homography_inliers
from roboeye.errors import InvalidInputError, OptionError
from roboeye.images import check_rgb, resize_long_side

Keypoints = Literal["orb", "sift"]
# TEBLID's sampling window relative to the keypoint size, per detector (OpenCV's TEBLID_create docs)
_WINDOW_SCALE = {"orb": 1.0, "sift": 6.75}
_BITS = {256: cv2.xfeatures2d.TEBLID_SIZE_256_BITS, 512: cv2.xfeatures2d.TEBLID_SIZE_512_BITS}


@dataclass(frozen=True)
class TeblidConfig:
    # features
    keypoints: Keypoints = "orb"  # the detector; "sift" is several times slower to detect
    long_side: int = 640  # images are resized to this long side before detection
    max_keypoints: int = 1500  # the strongest kept
    bits: int = 256  # descriptor length, 256 or 512
    # matching and verification
    ratio: float = 0.8  # Lowe's ratio test on Hamming distances
    min_matches: int = 8  # fewer tentative matches: score 0 without running RANSAC
    reprojection_px: float = 6.0  # MAGSAC++ threshold in the resized frame
    # calibration: p = sigmoid((weighted inliers - inlier_midpoint) / inlier_scale)
    inlier_midpoint: float = 15.0
    inlier_scale: float = 4.0
    coverage_power: float = 0.5  # as sift_ransac's (verification.reference_coverage); 0: the count alone

    def __post_init__(self) -> None:
        check_option_types("teblid", self)  # keypoints among them
        if self.bits not in _BITS:
            raise OptionError(f"teblid bits must be one of {sorted(_BITS)}, got {self.bits!r}")
        if self.long_side < 32 or self.max_keypoints < 1:
            raise OptionError(
                f"teblid long_side ({self.long_side}) must be >= 32 and max_keypoints "
                f"({self.max_keypoints}) >= 1"
            )
        if not 0 < self.ratio <= 1 or self.inlier_scale <= 0 or self.coverage_power < 0:
            raise OptionError(
                f"teblid ratio must be in (0, 1] (got {self.ratio}), inlier_scale > 0 (got "
                f"{self.inlier_scale}) and coverage_power >= 0 (got {self.coverage_power})"
            )

    @property
    def descriptor_bytes(self) -> int:
        return self.bits // 8


@dataclass
class PreparedQuery:
    points: np.ndarray  # (N, 2) float32, (x, y) in the resized frame
    descriptors: np.ndarray  # (N, bits / 8) uint8


class TeblidScorer(InlierVerifier):
    backend_id = "teblid"

    def __init__(self, config: TeblidConfig | None = None) -> None:
        self.cfg = config or TeblidConfig()

    def _detector(self) -> cv2.Feature2D:
        # made per call: OpenCV's Feature2D objects are not documented as thread-safe, and serving
        # prepares queries on several threads; making one costs about a microsecond
        if self.cfg.keypoints == "orb":
            return cv2.ORB_create(nfeatures=self.cfg.max_keypoints)
        return cv2.SIFT_create(
            nfeatures=self.cfg.max_keypoints, contrastThreshold=SiftSettings().contrast_threshold
        )

    def features(self, image: np.ndarray) -> PreparedQuery:
        """Keypoints and TEBLID descriptors of one RGB image."""
        check_rgb(image, "teblid image")
        grey = cv2.cvtColor(resize_long_side(image, self.cfg.long_side), cv2.COLOR_RGB2GRAY)
        keypoints = self._detector().detect(grey, None)
        teblid = cv2.xfeatures2d.TEBLID_create(_WINDOW_SCALE[self.cfg.keypoints], _BITS[self.cfg.bits])
        keypoints, descriptors = teblid.compute(grey, keypoints)  # drops keypoints too near the border
        if descriptors is None or not keypoints:
            empty = np.zeros((0, self.cfg.descriptor_bytes), np.uint8)
            return PreparedQuery(np.zeros((0, 2), np.float32), empty)
        keep = self.cfg.max_keypoints  # SIFT may add a second orientation past nfeatures
        points = np.array([kp.pt for kp in keypoints[:keep]], np.float32)  # (N, 2)
        return PreparedQuery(points, np.ascontiguousarray(descriptors[:keep], np.uint8))

    def precompute_reference(self, image: np.ndarray) -> dict[str, np.ndarray]:
        prepared = self.features(image)
        return {"points": prepared.points, "descriptors": prepared.descriptors}

    def prepare_query(self, image: np.ndarray) -> PreparedQuery:
        return self.features(image)

    def _reference(self, reference: ReferenceData) -> PreparedQuery:
        arrays = reference.arrays
        if "points" not in arrays or "descriptors" not in arrays:
            if reference.load_image is None:
                raise InvalidInputError(
                    f"reference {reference.reference_id} has no teblid features and no image"
                )
            return self.features(reference.load_image())
        points = np.asarray(arrays["points"], np.float32)
        descriptors = np.asarray(arrays["descriptors"])
        width = self.cfg.descriptor_bytes
        if descriptors.dtype != np.uint8 or descriptors.ndim != 2 or descriptors.shape[1] != width:
            raise InvalidInputError(
                f"reference {reference.reference_id}: teblid descriptors {descriptors.dtype} "
                f"{descriptors.shape}, expected uint8 (N, {width})"
            )
        if points.shape != (len(descriptors), 2):
            raise InvalidInputError(
                f"reference {reference.reference_id}: points {points.shape} for "
                f"{len(descriptors)} descriptors"
            )
        return PreparedQuery(points, descriptors)

    def reference_points(self, reference: ReferenceData) -> np.ndarray:
        return self._reference(reference).points

    @property
    def frame_long_side(self) -> int:
        return self.cfg.long_side

    def inliers(self, query: PreparedQuery, reference: ReferenceData) -> tuple[int, np.ndarray]:
        """Homography inliers between a query and one reference; also returns the (M, 4) inlier pairs."""
        ref = self._reference(reference)
        none = np.zeros((0, 4), np.float32)
        if len(query.descriptors) < 2 or len(ref.descriptors) < 2:
            return 0, none
        # the two nearest reference descriptors of each query descriptor, in bits; FAISS's brute force
        # found the same neighbours 4x faster than OpenCV's BFMatcher(NORM_HAMMING) (1500 x 1500: 2.7 ms)
        distances, neighbours = faiss.knn_hamming(query.descriptors, ref.descriptors, 2)  # (N, 2) each
        good = np.flatnonzero(distances[:, 0] < self.cfg.ratio * distances[:, 1])  # Lowe's ratio test
        if len(good) < self.cfg.min_matches:
            return 0, none
        matched = ref.points[neighbours[good, 0]]
        return homography_inliers(query.points[good], matched, self.cfg.reprojection_px)

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return dataclass_option_names(TeblidConfig)

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> TeblidScorer:
        return cls(TeblidConfig(**check_options(cls.backend_id, cls.option_names(), config)))

    def config(self) -> dict[str, Any]:
        return asdict(self.cfg)
