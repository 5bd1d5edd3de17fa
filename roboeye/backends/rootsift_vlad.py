"""Default 2D backend: RootSIFT aggregated by VLAD, whitened, fused with a colour histogram.

The codebook is learned from the catalog at index time (Jegou et al. 2010,
"Aggregating local descriptors into a compact image representation";
Arandjelovic and Zisserman 2013, "All about VLAD"). The whitening is either
PCA-whitening of the catalog's VLADs, with the colour histogram appended
after it, or, given labelled training photos, learned whitening of the joint
VLAD+colour vector (Radenovic et al. 2016, "CNN image retrieval learns from
BoW"): whiten by the covariance of (photo - its item's catalog image)
differences, then rotate by PCA, one affine map in all. No pretrained weights
are involved.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import faiss
import numpy as np

from roboeye.backends.base import (
    Blocks,
    GlobalEmbedder,
    block_rescaling,
    check_option_types,
    dataclass_option_names,
)
from roboeye.backends.sift_features import (
    SiftSettings,
    detect_sift,
    extract,
    root_sift,
    with_sift_settings,
)
from roboeye.backends.whitening import learned_whitening, training_pairs, unit_rows
from roboeye.errors import BundleError, OptionError
from roboeye.images import resize_long_side
from roboeye.local_features import LocalFeatures

CODEBOOK_FILE = "vlad_codebook.npy"
PCA_FILE = "vlad_pca.faiss"
LEARNED_WHITENING_FILE = "vlad_learned_whitening.faiss"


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
    # learned whitening, when training photos are given
    learned_pre_dim: int = 1024  # plain PCA of catalog + training vectors before learning
    learned_ridge: float = 0.1  # added to the matching-difference covariance, x its mean eigenvalue
    min_training_photos: int = 50
    # colour: share of the squared norm; with catalog-only whitening, gate training re-chooses it
    # among colour_weight_candidates on the calibration photos
    colour_weight: float = 0.5
    colour_weight_candidates: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 0.75)
    hue_bins: int = 12
    saturation_bins: int = 3
    value_bins: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        check_option_types("rootsift_vlad", self)
        candidates = tuple(float(w) for w in self.colour_weight_candidates)  # JSON gives a list
        object.__setattr__(self, "colour_weight_candidates", candidates)
        sizes = ("codebook_size", "pca_dim", "hue_bins", "saturation_bins", "value_bins")
        small = [f"{name} {getattr(self, name)}" for name in sizes if getattr(self, name) < 1]
        if small:
            raise OptionError(f"rootsift_vlad {', '.join(small)}: each must be >= 1")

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
    """Fit on the catalog (and training photos) with ``fit``; then ``embed`` gives unit vectors."""

    backend_id = "rootsift_vlad"
    learns_from_photos = True
    # micro-batched embed-gate serves more calls/s than unbatched at 16+ concurrent calls
    # (``python -m bench.run --only batching``, ``bench/services.py``)
    gains_from_batches = True

    def __init__(self, config: VladConfig | None = None) -> None:
        self.cfg = config or VladConfig()
        if not 0.0 <= self.cfg.colour_weight <= 1.0:
            raise ValueError(f"colour_weight must be in [0, 1], got {self.cfg.colour_weight}")
        self.centroids: np.ndarray | None = None  # (W, 128)
        self.pca: faiss.VectorTransform | None = None  # catalog PCA-whitening of the VLAD part
        self.learned: faiss.LinearTransform | None = None  # or learned whitening of VLAD + colour

    @property
    def dim(self) -> int:
        if self.learned is not None:
            return self.learned.d_out
        if self.pca is None:
            raise RuntimeError("the VLAD embedder is not fitted")
        return self.pca.d_out + self._colour_dim

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return dataclass_option_names(VladConfig)

    def part_weights(self) -> dict[str, tuple[float, tuple[float, ...]]]:
        """The colour weight, where it can change without refitting: with catalog-only whitening the
        two parts are unit vectors side by side, so a new weight only rescales them. Learned whitening
        mixes them (and would undo any rescaling), and a weight of 0 or 1 has lost one part."""
        w = self.cfg.colour_weight
        if self.pca is None or not 0.0 < w < 1.0:
            return {}
        return {"colour_weight": (w, tuple(self.cfg.colour_weight_candidates))}

    def reweighted(
        self, weights: dict[str, float]
    ) -> tuple[RootSiftVladEmbedder, Callable[[np.ndarray], np.ndarray]]:
        unknown = set(weights) - set(self.part_weights())
        if unknown:
            known = sorted(self.part_weights())
            raise ValueError(f"cannot re-weight {sorted(unknown)}; re-weightable now: {known}")
        new = float(weights.get("colour_weight", self.cfg.colour_weight))
        if not 0.0 <= new <= 1.0:
            raise ValueError(f"colour_weight must be in [0, 1], got {new}")
        copy = RootSiftVladEmbedder(replace(self.cfg, colour_weight=new))
        copy.centroids, copy.pca = self.centroids, self.pca
        return copy, block_rescaling(self.part_blocks(), copy.part_blocks())

    def part_blocks(self) -> Blocks:
        """The embedding's unit blocks and their shares of the squared norm: VLAD then colour with
        catalog-only whitening; one block with learned whitening (it mixes the two)."""
        if self.pca is None:
            return [(self.dim, 1.0)]
        w = self.cfg.colour_weight
        return [(self.pca.d_out, 1.0 - w), (self._colour_dim, w)]

    @property
    def _colour_dim(self) -> int:
        return self.cfg.hue_bins * self.cfg.saturation_bins * self.cfg.value_bins

    def _local_descriptors(self, rgb: np.ndarray) -> np.ndarray:
        _, descriptors = detect_sift(rgb, self.cfg.sift)
        return root_sift(descriptors)

    def _joint(self, vlads: np.ndarray, images: Sequence[np.ndarray]) -> np.ndarray:
        """VLAD and colour side by side, weighted by share of the squared norm: (N, W*128 + colour)."""
        colour = np.stack([colour_histogram(rgb, self.cfg) for rgb in images])
        w = self.cfg.colour_weight
        return np.concatenate([vlads * np.sqrt(1 - w), colour * np.sqrt(w)], axis=1).astype(np.float32)

    def fit(
        self,
        images: Sequence[np.ndarray],
        item_ids: Sequence[str] = (),
        training: Sequence[tuple[np.ndarray, str]] = (),
    ) -> None:
        if len(images) < 2:
            raise ValueError(f"the VLAD embedder needs at least 2 catalog images to fit, got {len(images)}")
        pairs = None  # (photo row, catalog row) of the same item, checked before the costly part
        if training:
            pairs = training_pairs(
                item_ids, [item for _, item in training], len(images), self.cfg.min_training_photos
            )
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
        if pairs is None:
            self.pca, self.learned = self._fit_pca(vectors), None
            return
        self.pca, self.learned = None, self._fit_learned(vectors, images, pairs, training)

    def _fit_learned(
        self,
        catalog_vlads: np.ndarray,
        images: Sequence[np.ndarray],
        pairs: np.ndarray,
        training: Sequence[tuple[np.ndarray, str]],
    ) -> faiss.LinearTransform:
        photos = [image for image, _ in training]
        photo_vlads = np.stack([vlad(self._local_descriptors(rgb), self.centroids) for rgb in photos])
        return learned_whitening(
            self._joint(catalog_vlads, images),
            self._joint(photo_vlads, photos),
            pairs,
            self.cfg.learned_pre_dim,
            self.cfg.pca_dim,
            self.cfg.learned_ridge,
        )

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
        return self.embed_with_features(images)[0]

    def local_features(self, images: Sequence[np.ndarray]) -> list[LocalFeatures]:
        """The N images' SIFT features, what the embedding aggregates and a SIFT verifier reuses."""
        return [extract(rgb, self.cfg.sift) for rgb in images]

    def embed_with_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        if self.centroids is None or (self.pca is None and self.learned is None):
            raise RuntimeError("the VLAD embedder is not fitted")
        features = self.local_features(images)
        vlads = np.stack([vlad(root_sift(f.descriptors), self.centroids) for f in features])
        if self.learned is not None:
            return unit_rows(self.learned.apply(self._joint(vlads, images))), features
        local = unit_rows(self.pca.apply(np.ascontiguousarray(vlads)))  # (N, d_out)
        return self._joint(local, images), features

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RootSiftVladEmbedder:
        return cls(VladConfig.from_dict(config))

    def config(self) -> dict[str, Any]:
        return asdict(self.cfg)

    def save(self, directory: Path) -> list[str]:
        if self.centroids is None or (self.pca is None and self.learned is None):
            raise RuntimeError("the VLAD embedder is not fitted")
        np.save(directory / CODEBOOK_FILE, self.centroids)
        name, transform = (
            (PCA_FILE, self.pca) if self.learned is None else (LEARNED_WHITENING_FILE, self.learned)
        )
        faiss.write_VectorTransform(transform, str(directory / name))
        return [CODEBOOK_FILE, name]

    @classmethod
    def load(cls, directory: Path, config: dict[str, Any]) -> RootSiftVladEmbedder:
        embedder = cls(VladConfig.from_dict(config))
        learned = (directory / LEARNED_WHITENING_FILE).exists()
        try:
            embedder.centroids = np.load(directory / CODEBOOK_FILE)
            transform = faiss.read_VectorTransform(
                str(directory / (LEARNED_WHITENING_FILE if learned else PCA_FILE))
            )
        except (OSError, RuntimeError, ValueError) as exc:
            raise BundleError(f"cannot read the VLAD embedder from {directory}: {exc}") from None
        if embedder.centroids.shape != (embedder.cfg.codebook_size, 128):
            raise BundleError(
                f"VLAD codebook in {directory} has shape {embedder.centroids.shape}, "
                f"expected ({embedder.cfg.codebook_size}, 128)"
            )
        expected_in = embedder.cfg.codebook_size * 128 + (embedder._colour_dim if learned else 0)
        if transform.d_in != expected_in:
            raise BundleError(
                f"the VLAD whitening in {directory} takes {transform.d_in}-d input, expected {expected_in}"
            )
        if learned:
            embedder.learned = transform
        else:
            embedder.pca = transform
        return embedder
