"""Default 2D backend: RootSIFT aggregated by VLAD, PCA-whitened, fused with a colour histogram.

The codebook and the PCA-whitening are learned from the catalog at index time
(Jegou et al. 2010, "Aggregating local descriptors into a compact image
representation"; Arandjelovic and Zisserman 2013, "All about VLAD"). No
pretrained weights are involved.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import faiss
import numpy as np

from roboeye.backends.base import GlobalEmbedder
from roboeye.backends.sift_features import SiftSettings, detect_sift, root_sift, with_sift_settings
from roboeye.errors import BundleError
from roboeye.images import resize_long_side

CODEBOOK_FILE = "vlad_codebook.npy"
PCA_FILE = "vlad_pca.faiss"


@dataclass(frozen=True)
class VladConfig:
    # local features
    sift: SiftSettings = SiftSettings()
    # aggregation
    codebook_size: int = 128  # VLAD words (64 -> 128: grocery 2D R@1 0.142 -> 0.230, packages 0.36 -> 0.56)
    codebook_sample: int = 200_000  # descriptors sampled from the catalog to fit the codebook
    pca_dim: int = 256  # upper bound; a small catalog gets at most (references - 1)
    pca_eigen_power: float = -0.5  # -0.5 = whitening, 0 = plain PCA rotation
    whitening_shrink: float = 1.0  # epsilon = shrink * mean eigenvalue added before whitening
    # colour
    colour_weight: float = 0.5  # share of the squared norm for colour (0.3 -> 0.5: eth80 +0.07)
    hue_bins: int = 12
    saturation_bins: int = 3
    value_bins: int = 3
    seed: int = 0

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> VladConfig:
        return cls(**with_sift_settings(values))


def vlad(descriptors: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """VLAD of (N, 128) RootSIFT over (W, 128) words: (W*128,), intra- and power-normalised."""
    words, width = centroids.shape
    out = np.zeros((words, width), np.float32)
    if len(descriptors):
        index = faiss.IndexFlatL2(width)
        index.add(centroids)
        _, assignment = index.search(descriptors, 1)
        np.add.at(out, assignment[:, 0], descriptors - centroids[assignment[:, 0]])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)  # intra-normalisation
    flat = out.ravel()
    flat = np.sign(flat) * np.sqrt(np.abs(flat))
    return flat / max(float(np.linalg.norm(flat)), 1e-12)


def colour_histogram(rgb: np.ndarray, config: VladConfig) -> np.ndarray:
    """Joint HSV histogram, square-rooted (Hellinger) and L2-normalised."""
    hsv = cv2.cvtColor(resize_long_side(rgb, 160), cv2.COLOR_RGB2HSV)
    bins = [config.hue_bins, config.saturation_bins, config.value_bins]
    hist = cv2.calcHist([hsv], [0, 1, 2], None, bins, [0, 180, 0, 256, 0, 256]).ravel()
    hist = np.sqrt(hist / max(float(hist.sum()), 1.0))
    return (hist / max(float(np.linalg.norm(hist)), 1e-12)).astype(np.float32)


class RootSiftVladEmbedder(GlobalEmbedder):
    """Fit on the catalog with ``fit``; then ``embed`` gives unit vectors of ``dim`` dimensions."""

    backend_id = "rootsift_vlad"

    def __init__(self, config: VladConfig | None = None) -> None:
        self.cfg = config or VladConfig()
        if not 0.0 <= self.cfg.colour_weight <= 1.0:
            raise ValueError(f"colour_weight must be in [0, 1], got {self.cfg.colour_weight}")
        self.centroids: np.ndarray | None = None  # (W, 128)
        self.pca: faiss.VectorTransform | None = None

    @property
    def dim(self) -> int:
        if self.pca is None:
            raise RuntimeError("the VLAD embedder is not fitted")
        return self.pca.d_out + self._colour_dim

    @property
    def _colour_dim(self) -> int:
        return self.cfg.hue_bins * self.cfg.saturation_bins * self.cfg.value_bins

    def _local_descriptors(self, rgb: np.ndarray) -> np.ndarray:
        _, descriptors = detect_sift(rgb, self.cfg.sift)
        return root_sift(descriptors)

    def fit(self, images: Sequence[np.ndarray]) -> None:
        if len(images) < 2:
            raise ValueError(f"the VLAD embedder needs at least 2 catalog images to fit, got {len(images)}")
        per_image = [self._local_descriptors(rgb) for rgb in images]
        pooled = np.concatenate([d for d in per_image if len(d)] or [np.zeros((0, 128), np.float32)])
        if len(pooled) < self.cfg.codebook_size:
            raise ValueError(
                f"the catalog gave {len(pooled)} SIFT descriptors, fewer than the "
                f"{self.cfg.codebook_size} codebook words"
            )
        rng = np.random.default_rng(self.cfg.seed)
        if len(pooled) > self.cfg.codebook_sample:
            pooled = pooled[rng.choice(len(pooled), self.cfg.codebook_sample, replace=False)]
        kmeans = faiss.Kmeans(128, self.cfg.codebook_size, niter=25, seed=self.cfg.seed, verbose=False)
        kmeans.train(np.ascontiguousarray(pooled))
        self.centroids = kmeans.centroids.astype(np.float32)
        vectors = np.stack([vlad(d, self.centroids) for d in per_image])  # (N, W*128)
        self.pca = self._fit_pca(vectors)

    def _fit_pca(self, vectors: np.ndarray) -> faiss.PCAMatrix:
        d_out = min(self.cfg.pca_dim, len(vectors) - 1)
        pca = faiss.PCAMatrix(vectors.shape[1], d_out, self.cfg.pca_eigen_power)
        # Shrink the whitening towards the mean eigenvalue, so directions a small
        # catalog barely spans are not blown up into noise.
        centred = vectors - vectors.mean(axis=0)
        pca.epsilon = self.cfg.whitening_shrink * float((centred**2).sum(axis=1).mean()) / d_out
        pca.train(np.ascontiguousarray(vectors))
        return pca

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        if self.centroids is None or self.pca is None:
            raise RuntimeError("the VLAD embedder is not fitted")
        vlads = np.stack([vlad(self._local_descriptors(rgb), self.centroids) for rgb in images])
        local = self.pca.apply(np.ascontiguousarray(vlads))  # (N, d_out)
        local /= np.maximum(np.linalg.norm(local, axis=1, keepdims=True), 1e-12)
        colour = np.stack([colour_histogram(rgb, self.cfg) for rgb in images])
        w = self.cfg.colour_weight
        return np.concatenate([local * np.sqrt(1 - w), colour * np.sqrt(w)], axis=1).astype(np.float32)

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RootSiftVladEmbedder:
        return cls(VladConfig.from_dict(config))

    def config(self) -> dict[str, Any]:
        return asdict(self.cfg)

    def save(self, directory: Path) -> list[str]:
        if self.centroids is None or self.pca is None:
            raise RuntimeError("the VLAD embedder is not fitted")
        np.save(directory / CODEBOOK_FILE, self.centroids)
        faiss.write_VectorTransform(self.pca, str(directory / PCA_FILE))
        return [CODEBOOK_FILE, PCA_FILE]

    @classmethod
    def load(cls, directory: Path, config: dict[str, Any]) -> RootSiftVladEmbedder:
        embedder = cls(VladConfig.from_dict(config))
        try:
            embedder.centroids = np.load(directory / CODEBOOK_FILE)
            embedder.pca = faiss.read_VectorTransform(str(directory / PCA_FILE))
        except (OSError, RuntimeError, ValueError) as exc:
            raise BundleError(f"cannot read the VLAD embedder from {directory}: {exc}") from None
        if embedder.centroids.shape != (embedder.cfg.codebook_size, 128):
            raise BundleError(
                f"VLAD codebook in {directory} has shape {embedder.centroids.shape}, "
                f"expected ({embedder.cfg.codebook_size}, 128)"
            )
        return embedder
