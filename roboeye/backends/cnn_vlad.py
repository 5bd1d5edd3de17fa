"""``cnn_vlad`` global embedder: the ``cnn`` and ``rootsift_vlad`` embeddings side by side.

Each part is a unit vector, fitted and whitened on its own (catalog-only, or learned from training
photos); the combination is ``[sqrt(w) cnn, sqrt(1 - w) vlad]`` with ``w = cnn_weight``, a unit vector
whose cosine is w x the CNN's cosine + (1 - w) x VLAD's. Because the parts are never mixed, ``w`` can
change without refitting (``part_weights``/``reweighted``), and so can the VLAD part's own colour
weight where it has one (catalog-only whitening): gate training searches the two together on the
calibration photos. ``w`` 0 or 1 is one part alone, reachable from any 0 < w < 1 (the other part
scaled to 0) and final: the part at 0 is zeros, and is not computed.

The VLAD part's SIFT features come out of ``embed_with_features`` (at ``w`` 1 too, without the VLAD
aggregation), so the SIFT verifier reuses them.

Legend: N images, D = D_cnn + D_vlad.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from roboeye.backends.base import Blocks, GlobalEmbedder, block_rescaling, check_options
from roboeye.backends.cnn_embedder import CnnEmbedder
from roboeye.backends.rootsift_vlad import RootSiftVladEmbedder
from roboeye.errors import BundleError, OptionError
from roboeye.local_features import LocalFeatures

DEFAULT_CANDIDATES = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)  # 0 and 1: a part alone


class CnnVladEmbedder(GlobalEmbedder):
    backend_id: ClassVar[str] = "cnn_vlad"
    learns_from_photos: ClassVar[bool] = True
    gains_from_batches: ClassVar[bool] = True

    def __init__(
        self,
        cnn: CnnEmbedder,
        vlad: RootSiftVladEmbedder,
        cnn_weight: float = 0.5,
        cnn_weight_candidates: Sequence[float] = DEFAULT_CANDIDATES,
    ) -> None:
        """``cnn_weight``: the CNN part's share of the squared norm, in [0, 1]."""
        if isinstance(cnn_weight_candidates, (str, bytes)) or not isinstance(cnn_weight_candidates, Sequence):
            raise OptionError(
                "cnn_weight_candidates must be a list of numbers, got " + repr(cnn_weight_candidates)
            )
        for w in (cnn_weight, *cnn_weight_candidates):
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.0 <= w <= 1.0:
                raise OptionError(f"cnn_weight and its candidates must be numbers in [0, 1], got {w!r}")
        self.cnn, self.vlad = cnn, vlad
        self.cnn_weight = float(cnn_weight)
        self.cnn_weight_candidates = tuple(float(w) for w in cnn_weight_candidates)

    @property
    def dim(self) -> int:
        return self.cnn.dim + self.vlad.dim

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return frozenset({"cnn", "vlad", "cnn_weight", "cnn_weight_candidates"})

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> CnnVladEmbedder:
        """Top-level ``cnn_weight``/``cnn_weight_candidates``; ``cnn={...}`` and ``vlad={...}`` are each
        part's own options, checked by that part."""
        options = check_options(cls.backend_id, cls.option_names(), options)
        return cls(
            CnnEmbedder.from_options(dict(options.get("cnn", {}))),
            RootSiftVladEmbedder.from_options(dict(options.get("vlad", {}))),
            **{k: options[k] for k in ("cnn_weight", "cnn_weight_candidates") if k in options},
        )

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> CnnVladEmbedder:
        """From a recorded ``config()`` (each part's config as that part records it)."""
        return cls(
            CnnEmbedder.from_config(dict(config.get("cnn", {}))),
            RootSiftVladEmbedder.from_config(dict(config.get("vlad", {}))),
            float(config.get("cnn_weight", 0.5)),
            tuple(config.get("cnn_weight_candidates", DEFAULT_CANDIDATES)),
        )

    def fit(
        self,
        images: Sequence[np.ndarray],
        item_ids: Sequence[str] = (),
        training: Sequence[tuple[np.ndarray, str]] = (),
    ) -> None:
        self.vlad.fit(images, item_ids, training)
        self.cnn.fit(images, item_ids, training)

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return self.embed_with_features(images)[0]

    def embed_with_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[LocalFeatures]]:
        w, n = self.cnn_weight, len(images)
        if w < 1.0:
            vlad, features = self.vlad.embed_with_features(images)  # (N, D_vlad) unit rows
        else:  # the verifier's SIFT features still
            vlad, features = np.zeros((n, self.vlad.dim), np.float32), self.vlad.local_features(images)
        cnn = self.cnn.embed(images) if w > 0.0 else np.zeros((n, self.cnn.dim), np.float32)  # (N, D_cnn)
        return np.concatenate([cnn * np.sqrt(w), vlad * np.sqrt(1 - w)], axis=1).astype(np.float32), features

    def part_weights(self) -> dict[str, tuple[float, tuple[float, ...]]]:
        """The CNN weight and the VLAD part's own, unless the CNN weight is 0 or 1 (a part is lost
        and cannot be scaled back: the embedder is final)."""
        if not 0.0 < self.cnn_weight < 1.0:
            return {}
        return {"cnn_weight": (self.cnn_weight, self.cnn_weight_candidates), **self.vlad.part_weights()}

    def part_blocks(self) -> Blocks:
        """The CNN's unit block, then the VLAD part's (``RootSiftVladEmbedder.part_blocks``)."""
        w = self.cnn_weight
        return [(self.cnn.dim, w)] + [(size, (1.0 - w) * share) for size, share in self.vlad.part_blocks()]

    def reweighted(
        self, weights: dict[str, float]
    ) -> tuple[CnnVladEmbedder, Callable[[np.ndarray], np.ndarray]]:
        """Any of ``part_weights`` at once; the map stays one scaling per block (``block_rescaling``)."""
        known = self.part_weights()
        unknown = set(weights) - set(known)
        if unknown or not known:
            raise ValueError(f"cannot re-weight {sorted(unknown)}; re-weightable now: {sorted(known)}")
        vlad_weights = {name: value for name, value in weights.items() if name != "cnn_weight"}
        vlad = self.vlad.reweighted(vlad_weights)[0] if vlad_weights else self.vlad
        new = weights.get("cnn_weight", self.cnn_weight)
        copy = CnnVladEmbedder(self.cnn, vlad, new, self.cnn_weight_candidates)
        return copy, block_rescaling(self.part_blocks(), copy.part_blocks())

    def config(self) -> dict[str, Any]:
        return {
            "cnn_weight": self.cnn_weight,
            "cnn_weight_candidates": list(self.cnn_weight_candidates),
            "cnn": self.cnn.config(),
            "vlad": self.vlad.config(),
        }

    def save(self, directory: Path) -> list[str]:
        return self.cnn.save(directory) + self.vlad.save(directory)  # the parts' file names differ

    @classmethod
    def load(cls, directory: Path, config: dict[str, Any]) -> CnnVladEmbedder:
        if "cnn" not in config or "vlad" not in config:
            raise BundleError(f"the cnn_vlad config in {directory} lacks its cnn or vlad part")
        return cls(
            CnnEmbedder.load(directory, config["cnn"]),
            RootSiftVladEmbedder.load(directory, config["vlad"]),
            float(config.get("cnn_weight", 0.5)),
            tuple(config.get("cnn_weight_candidates", DEFAULT_CANDIDATES)),
        )
