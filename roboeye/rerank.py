"""Stage two as a domain object: score a query's views against K catalog references.

``score_stage_two`` is the one place a query's views meet K references: the geometric
score of each pair (mean over the views) and, where asked, the words read on the views
against the pool items' words (``roboeye.text``). The geometric_rerank service wraps
``RerankEngine``; in-process evaluation and gate training use it through
``LocalReranker``, and the offline evidence (``indexer/evidence.py``) calls ``score_stage_two`` itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from roboeye.answers import StageTwoScores
from roboeye.backends import GeometricScorer, scorer_class
from roboeye.backends.text_reader import Region, TextReader
from roboeye.bundle import Manifest, read_manifest
from roboeye.catalog import ReferenceStore, load_catalog_text, load_reference_store, load_text_reader
from roboeye.errors import CatalogMismatchError, InvalidInputError
from roboeye.images import ImageLimits, decode_views
from roboeye.local_features import FeatureLayout, LocalFeatures
from roboeye.text import CatalogText, words_of

PAIRS_PER_CHECK = 4  # pairs scored between two checks of the call's deadline and cancellation
# A line whose centre lies this far (share of the view's long side) outside the matched item's
# outline is still its own: the outline is the hull of its reference's keypoints, and a pack's
# edge, where a flavour is often printed, has few of them.
OUTLINE_MARGIN = 0.05


@dataclass
class QueryViews:
    """One query: the encoded views as received, the decoded RGB arrays (S views) and, where stage one
    extracted some, the views' local features (``GlobalEmbedder.embed_with_features``)."""

    encoded: list[bytes]
    images: list[np.ndarray]
    features: list[LocalFeatures] | None = None


def scorer_takes_features(scorer: GeometricScorer, features: Sequence[Any] | None) -> bool:
    """Whether ``scorer`` can use these per-view local features instead of the views' pixels."""
    return bool(features) and all(scorer.accepts_features(f) for f in features)


class Reranker(Protocol):
    """What embed-gate needs from stage two, in process or over gRPC."""

    def rerank(
        self,
        catalog_version: str,
        views: QueryViews,
        reference_ids: Sequence[int],
        timeout: float | None,
        read_text: bool = False,
    ) -> StageTwoScores:
        """The references' scores, in order, and with ``read_text`` the words read on the views
        against the items' (where the bundle has a reader and words)."""


@dataclass
class RerankCatalog:
    """One catalog version as the re-ranker has loaded it from its bundle: the references' stored
    features, the geometric scorer, the items' words and the text reader."""

    manifest: Manifest
    store: ReferenceStore
    scorer: GeometricScorer
    text: CatalogText | None = None  # the items' words; None: the catalog knows none
    reader: TextReader | None = None  # reads the query's words; None: the bundle reads none

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def can_read(self) -> bool:
        """Whether it can read a query's words and score them against the items' words."""
        return self.reader is not None and self.text is not None

    @classmethod
    def load(cls, path: Path | str) -> RerankCatalog:
        manifest = read_manifest(path)
        spec = manifest.content.scorer
        scorer = scorer_class(spec.backend).from_config(spec.config)
        store = load_reference_store(manifest, with_features=True)
        return cls(manifest, store, scorer, load_catalog_text(manifest), load_text_reader(manifest))


def pool_items_of(store: ReferenceStore, reference_ids: Sequence[int]) -> list[str]:
    """The distinct items of ``reference_ids``, in their order."""
    return list(dict.fromkeys(store.item_ids[int(r)] for r in reference_ids))


def score_stage_two(
    catalog: RerankCatalog,
    images: Sequence[np.ndarray | None],
    reference_ids: Sequence[int],
    features: Sequence[Any] | None = None,
    read_text: bool = False,
    stop: Callable[[], None] = lambda: None,
) -> StageTwoScores:
    """Score one query's S views against K references: geometry always, words with ``read_text``
    (which needs the views' pixels and a catalog with a reader and words).

    With ``features`` the scorer takes, the views are prepared from them and ``images`` may be None
    each (not decoded) unless the words are read. ``stop`` (which raises to end the call) runs
    before each view, each PAIRS_PER_CHECK pairs and each view read."""
    scorer = catalog.scorer
    from_features = scorer_takes_features(scorer, features)
    reads = read_text and catalog.can_read  # a bundle without a reader or words reads nothing
    if (reads or not from_features) and any(image is None for image in images):
        raise InvalidInputError("the views were not decoded and their local features do not fit")
    references = [catalog.store.reference(int(r)) for r in reference_ids]
    prepare_seconds = pair_seconds = 0.0
    per_view = []  # S x (K,)
    prepared = []
    for i, image in enumerate(images):
        stop()
        t = time.perf_counter()
        query = scorer.prepare_features(features[i]) if from_features else scorer.prepare_query(image)
        prepared.append(query)
        prepare_seconds += time.perf_counter() - t
        parts = []
        for start in range(0, len(references), PAIRS_PER_CHECK):
            stop()
            t = time.perf_counter()
            parts.append(scorer.score(query, references[start : start + PAIRS_PER_CHECK]))
            pair_seconds += time.perf_counter() - t
        per_view.append(np.concatenate(parts) if parts else np.zeros(0, np.float32))
    geometric = np.mean(per_view, axis=0).astype(np.float32) if per_view else np.zeros(0, np.float32)
    scores = StageTwoScores(geometric, prepare_seconds=prepare_seconds, pair_seconds=pair_seconds)
    if reads:
        t = time.perf_counter()
        # the words on the item geometry matched best, not on its neighbours in the view
        best = references[int(np.argmax(geometric))] if len(references) else None
        lines = []
        for query, image in zip(prepared, images, strict=True):
            stop()
            outline = None if best is None else scorer.item_outline(query, best, image.shape[:2])
            region = None if outline is None else Region(outline, OUTLINE_MARGIN * max(image.shape[:2]))
            lines += [line.text for line in catalog.reader.read_lines(image, region)]
        scores.words = words_of(lines)  # each distinct word of the views once
        scores.text = catalog.text.score(scores.words, pool_items_of(catalog.store, reference_ids))
        scores.read_seconds = time.perf_counter() - t
    return scores


class RerankEngine:
    """``validate`` and ``decode_views`` run before any pixel is decoded or scored; ``rerank`` calls
    ``stop`` (which raises to end the call) between views and pairs (``score_stage_two``)."""

    def __init__(
        self,
        catalog: RerankCatalog,
        max_pairs: int = 64,
        max_views: int = 3,
        limits: ImageLimits | None = None,
    ) -> None:
        self.catalog = catalog
        # the catalog's own pool (K, its bundle's choice) always fits: a smaller cap would refuse
        # every call its embed-gate makes
        self.max_pairs = max(max_pairs, catalog.manifest.content.rerank.pool_size)
        self.max_views = max_views
        self.limits = limits or ImageLimits()

    def validate(self, catalog_version: str, view_count: int, reference_ids: Sequence[int]) -> None:
        """Check a request's shape and catalog version; cheap, so it runs first."""
        if not catalog_version:
            raise InvalidInputError("catalog_version is empty: name the catalog the reference ids come from")
        if catalog_version != self.catalog.version:
            raise CatalogMismatchError(
                f"references are from catalog {catalog_version[:128]!r}, "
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

    @property
    def feature_layout(self) -> FeatureLayout | None:
        """The local features the bundle's scorer takes instead of a view's pixels (None: none)."""
        return self.catalog.scorer.feature_layout

    def needs_pixels(self, features: Sequence[Any] | None, read_text: bool = False) -> bool:
        """Whether a call with these local features must decode its views (or read their words)."""
        reads = read_text and self.catalog.can_read
        return reads or not scorer_takes_features(self.catalog.scorer, features)

    def rerank(
        self,
        catalog_version: str,
        images: Sequence[np.ndarray | None],
        reference_ids: Sequence[int],
        stop: Callable[[], None] = lambda: None,
        features: Sequence[Any] | None = None,
        read_text: bool = False,
    ) -> StageTwoScores:
        """``score_stage_two`` of a validated call."""
        self.validate(catalog_version, len(images), reference_ids)
        return score_stage_two(self.catalog, images, reference_ids, features, read_text, stop)


class LocalReranker:
    """The Reranker protocol served in process by a RerankEngine (no decode: it reuses the arrays)."""

    def __init__(self, engine: RerankEngine) -> None:
        self.engine = engine

    def rerank(
        self,
        catalog_version: str,
        views: QueryViews,
        reference_ids: Sequence[int],
        timeout: float | None,
        read_text: bool = False,
    ) -> StageTwoScores:
        return self.engine.rerank(
            catalog_version, views.images, reference_ids, features=views.features, read_text=read_text
        )
