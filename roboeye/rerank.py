"""Stage two as a domain object: score a query's views against K catalog references.

The geometric_rerank service wraps ``RerankEngine``; in-process evaluation and
gate training use it directly through ``LocalReranker``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from roboeye.backends import GeometricScorer, scorer_class
from roboeye.bundle import Manifest, read_manifest
from roboeye.catalog import ReferenceStore, load_reference_store
from roboeye.errors import CatalogMismatchError, InvalidInputError


@dataclass
class QueryViews:
    """One query: the encoded views as received and the decoded RGB arrays (S views)."""

    encoded: list[bytes]
    images: list[np.ndarray]


class Reranker(Protocol):
    """What embed-gate needs from stage two, in process or over gRPC."""

    def rerank(
        self, catalog_version: str, views: QueryViews, reference_ids: Sequence[int], timeout: float | None
    ) -> np.ndarray:
        """(K,) float32 scores in [0, 1], one per reference id, in order."""


@dataclass
class RerankCatalog:
    manifest: Manifest
    store: ReferenceStore
    scorer: GeometricScorer

    @property
    def version(self) -> str:
        return self.manifest.version

    @classmethod
    def load(cls, path: Path) -> RerankCatalog:
        manifest = read_manifest(path)
        spec = manifest.data["scorer"]
        scorer = scorer_class(spec["backend"]).from_config(spec["config"])
        return cls(manifest, load_reference_store(manifest, with_features=True), scorer)


class RerankEngine:
    def __init__(self, catalog: RerankCatalog, max_pairs: int = 64) -> None:
        self.catalog = catalog
        self.max_pairs = max_pairs

    def rerank(
        self, catalog_version: str, images: Sequence[np.ndarray], reference_ids: Sequence[int]
    ) -> np.ndarray:
        """Mean over the S views of each view's score against each of the K references: (K,)."""
        if catalog_version and catalog_version != self.catalog.version:
            raise CatalogMismatchError(
                f"references are from catalog {catalog_version}, this re-ranker serves {self.catalog.version}"
            )
        if not images:
            raise InvalidInputError("no query views to re-rank")
        if not reference_ids:
            raise InvalidInputError("no reference ids to re-rank against")
        if len(reference_ids) > self.max_pairs:
            raise InvalidInputError(
                f"got {len(reference_ids)} reference ids, at most {self.max_pairs} allowed"
            )
        references = [self.catalog.store.reference(int(r)) for r in reference_ids]
        scorer = self.catalog.scorer
        per_view = [scorer.score(scorer.prepare_query(image), references) for image in images]  # S x (K,)
        return np.mean(per_view, axis=0).astype(np.float32)


class LocalReranker:
    """The Reranker protocol served in process by a RerankEngine (no decode: it reuses the arrays)."""

    def __init__(self, engine: RerankEngine) -> None:
        self.engine = engine

    def rerank(
        self, catalog_version: str, views: QueryViews, reference_ids: Sequence[int], timeout: float | None
    ) -> np.ndarray:
        return self.engine.rerank(catalog_version, views.images, reference_ids)
