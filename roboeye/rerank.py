"""Stage two as a domain object: score a query's views against K catalog references.

The geometric_rerank service wraps ``RerankEngine``; in-process evaluation and
gate training use it directly through ``LocalReranker``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from roboeye.backends import GeometricScorer, scorer_class
from roboeye.bundle import Manifest, read_manifest
from roboeye.catalog import ReferenceStore, load_reference_store
from roboeye.errors import CatalogMismatchError, InvalidInputError
from roboeye.images import ImageLimits, decode_views


@dataclass
class QueryViews:
    """One query: the encoded views as received, the decoded RGB arrays (S views) and, where stage one
    extracted some, the views' local features (``GlobalEmbedder.embed_with_features``)."""

    encoded: list[bytes]
    images: list[np.ndarray]
    features: list[Any] | None = None


def scorer_takes_features(scorer: GeometricScorer, features: Sequence[Any] | None) -> bool:
    """Whether ``scorer`` can use these per-view local features instead of the views' pixels."""
    return bool(features) and all(scorer.accepts_features(f) for f in features)


class Reranker(Protocol):
    """What embed-gate needs from stage two, in process or over gRPC."""

    def rerank(
        self, catalog_version: str, views: QueryViews, reference_ids: Sequence[int], timeout: float | None
    ) -> np.ndarray:
        """(K,) float32 scores in [0, 1], one per reference id, in order."""


@dataclass
class RerankBundle:
    manifest: Manifest
    store: ReferenceStore
    scorer: GeometricScorer

    @property
    def version(self) -> str:
        return self.manifest.version

    @classmethod
    def load(cls, path: Path | str) -> RerankBundle:
        manifest = read_manifest(path)
        spec = manifest.content.scorer
        scorer = scorer_class(spec.backend).from_config(spec.config)
        return cls(manifest, load_reference_store(manifest, with_features=True), scorer)


class RerankEngine:
    """``validate`` and ``decode_views`` run before any pixel is decoded or scored; ``rerank`` calls
    ``stop`` (which raises to end the call) before each view and each ``pairs_per_check`` pairs."""

    def __init__(
        self,
        catalog: RerankBundle,
        max_pairs: int = 64,
        max_views: int = 3,
        limits: ImageLimits | None = None,
        pairs_per_check: int = 4,
    ) -> None:
        self.catalog = catalog
        self.max_pairs = max_pairs
        self.max_views = max_views
        self.limits = limits or ImageLimits()
        self.pairs_per_check = pairs_per_check

    def validate(self, catalog_version: str, view_count: int, reference_ids: Sequence[int]) -> None:
        """Check a request's shape and catalog version; cheap, so it runs first."""
        if not catalog_version:
            raise InvalidInputError("catalog_version is empty: name the catalog the reference ids come from")
        if catalog_version != self.catalog.version:
            raise CatalogMismatchError(
                f"references are from catalog {catalog_version[:128]}, "
                f"this re-ranker serves {self.catalog.version}"
            )
        if not view_count:
            raise InvalidInputError("no query views to re-rank")
        if view_count > self.max_views:
            raise InvalidInputError(f"got {view_count} views, at most {self.max_views} allowed")
        if not reference_ids:
            raise InvalidInputError("no reference ids to re-rank against")
        if len(reference_ids) > self.max_pairs:
            raise InvalidInputError(
                f"got {len(reference_ids)} reference ids, at most {self.max_pairs} allowed"
            )
        count = len(self.catalog.store.item_ids)
        bad = [int(r) for r in reference_ids if not 0 <= int(r) < count]
        if bad:
            raise InvalidInputError(f"reference id {bad[0]} is out of range [0, {count})")

    def decode_views(self, views: Sequence[bytes], deadline: float | None = None) -> list[np.ndarray]:
        """Every header checked first, then each view decoded (within the process's decode budget)."""
        return decode_views(views, self.limits, deadline)

    def takes_features(self, features: Sequence[Any] | None) -> bool:
        return scorer_takes_features(self.catalog.scorer, features)

    def rerank(
        self,
        catalog_version: str,
        images: Sequence[np.ndarray | None],
        reference_ids: Sequence[int],
        stop: Callable[[], None] = lambda: None,
        features: Sequence[Any] | None = None,
    ) -> np.ndarray:
        """Mean over the S views of each view's score against each of the K references: (K,).

        With ``features`` the scorer ``takes_features``, the views are prepared from them and
        ``images`` may be None each (not decoded)."""
        self.validate(catalog_version, len(images), reference_ids)
        from_features = self.takes_features(features)
        if not from_features and any(image is None for image in images):
            raise InvalidInputError("the views were not decoded and their local features do not fit")
        references = [self.catalog.store.reference(int(r)) for r in reference_ids]
        scorer = self.catalog.scorer
        step = self.pairs_per_check
        per_view = []  # S x (K,)
        for i, image in enumerate(images):
            stop()
            query = scorer.prepare_features(features[i]) if from_features else scorer.prepare_query(image)
            parts = []
            for start in range(0, len(references), step):
                stop()
                parts.append(scorer.score(query, references[start : start + step]))
            per_view.append(np.concatenate(parts))
        return np.mean(per_view, axis=0).astype(np.float32)


class LocalReranker:
    """The Reranker protocol served in process by a RerankEngine (no decode: it reuses the arrays)."""

    def __init__(self, engine: RerankEngine) -> None:
        self.engine = engine

    def rerank(
        self, catalog_version: str, views: QueryViews, reference_ids: Sequence[int], timeout: float | None
    ) -> np.ndarray:
        return self.engine.rerank(catalog_version, views.images, reference_ids, features=views.features)
