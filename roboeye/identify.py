"""Stage one and the gate as a domain object: decode, embed, search, gate, re-rank when it helps, merge.

The embed_gate service, ``roboeye eval`` and gate training all call
``IdentifyEngine.identify``; only the ``Reranker`` behind it differs.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roboeye.backends import GlobalEmbedder
from roboeye.bundle import Manifest, read_manifest
from roboeye.catalog import CatalogIndex, ReferenceStore, load_embedder, load_index, load_reference_store
from roboeye.errors import CancelledError, CatalogMismatchError, InvalidInputError, RerankFailedError
from roboeye.gate import GATE_FILE, TrainedGate, gate_input
from roboeye.images import ImageLimits, decode_views
from roboeye.rerank import QueryViews, Reranker

log = logging.getLogger(__name__)


class RerankPolicy(enum.Enum):
    AUTO = "auto"
    ALWAYS = "always"
    NEVER = "never"


@dataclass(frozen=True)
class IdentifySettings:
    limits: ImageLimits = ImageLimits()
    max_views: int = 3
    default_top_k: int = 5
    max_top_k: int = 100
    pool_size: int | None = None  # K; None = the bundle's
    min_rerank_seconds: float = 0.05  # skip re-ranking (degraded) when less time than this is left


@dataclass
class IdentifyRequest:
    views: list[bytes]
    candidate_item_ids: list[str] = field(default_factory=list)
    top_k: int = 0
    policy: RerankPolicy = RerankPolicy.AUTO
    deadline: float | None = None  # time.monotonic() value by which the answer is due


@dataclass
class Match:
    item_id: str
    score: float
    score_2d: float
    geometric_score: float | None
    rank_2d: int  # 1-based
    reference_id: str


@dataclass
class StageTimings:
    decode_seconds: float = 0.0
    embed_seconds: float = 0.0
    search_seconds: float = 0.0
    gate_seconds: float = 0.0
    rerank_seconds: float = 0.0
    total_seconds: float = 0.0


@dataclass
class Identification:
    matches: list[Match]
    reranked: bool
    gate_probability: float | None
    degraded: bool
    degraded_reason: str
    catalog_version: str
    timings: StageTimings
    embedding: np.ndarray  # (D,) the fused query embedding the gate saw
    ranking_2d: list[str]  # every searched item in stage-one order
    scores_2d: list[float]  # their stage-one scores
    pool_items: int = 0  # how many of ranking_2d the K re-ranked references cover (0 = unknown)


@dataclass
class IdentifyCatalog:
    manifest: Manifest
    embedder: GlobalEmbedder
    index: CatalogIndex
    store: ReferenceStore
    gate: TrainedGate | None

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def pool_size(self) -> int:
        return int(self.manifest.data["rerank"]["pool_size"])

    @property
    def fusion_weight(self) -> float:
        return float(self.manifest.data["rerank"]["fusion_weight"])

    @classmethod
    def load(cls, path: Path) -> IdentifyCatalog:
        manifest = read_manifest(path)
        store = load_reference_store(manifest, with_features=False)
        embedder = load_embedder(manifest)
        gate = None
        if GATE_FILE in manifest.data["files"]:
            gate = TrainedGate.load(manifest.file(GATE_FILE), embedder.dim)
        return cls(manifest, embedder, load_index(manifest, store.item_ids), store, gate)


def rank_items(
    ref_scores: np.ndarray, ref_ids: np.ndarray, item_of_reference: np.ndarray
) -> list[tuple[str, int, float]]:
    """Items in order of their best reference: (item_id, best ref id, best score); input sorted by score."""
    seen: dict[str, tuple[str, int, float]] = {}
    for score, ref in zip(ref_scores.tolist(), ref_ids.tolist(), strict=True):
        item = item_of_reference[ref]
        if item not in seen:
            seen[item] = (item, ref, score)
    return list(seen.values())


class IdentifyEngine:
    def __init__(
        self, catalog: IdentifyCatalog, reranker: Reranker, settings: IdentifySettings | None = None
    ) -> None:
        self.catalog = catalog
        self.reranker = reranker
        self.settings = settings or IdentifySettings()

    @property
    def pool_size(self) -> int:
        return self.settings.pool_size or self.catalog.pool_size

    def validate(self, request: IdentifyRequest) -> int:
        """Check the request's shape; returns the effective top_k."""
        s = self.settings
        if not request.views:
            raise InvalidInputError("the request has no views; send 1 to 3 encoded images")
        if len(request.views) > s.max_views:
            raise InvalidInputError(f"got {len(request.views)} views, at most {s.max_views} allowed")
        if request.top_k < 0 or request.top_k > s.max_top_k:
            raise InvalidInputError(
                f"top_k is {request.top_k}, it must be in [1, {s.max_top_k}] (0 = default)"
            )
        self.catalog.index.check_candidates(request.candidate_item_ids)  # before any decode or embed
        return request.top_k or s.default_top_k

    def decode(self, request: IdentifyRequest) -> QueryViews:
        images = decode_views(request.views, self.settings.limits, request.deadline)
        return QueryViews(list(request.views), images)

    def identify(
        self,
        request: IdentifyRequest,
        embed: Callable[[list[np.ndarray]], np.ndarray] | None = None,
        cancelled: threading.Event | None = None,
    ) -> Identification:
        """Answer one request. ``embed`` replaces the direct embedder call (the service batches it);
        ``cancelled`` set by the caller stops the work before re-ranking."""
        start = time.perf_counter()
        timings = StageTimings()
        top_k = self.validate(request)
        catalog = self.catalog

        views = self.decode(request)
        t = time.perf_counter()
        timings.decode_seconds = t - start

        embedding = embed(views.images) if embed else catalog.embedder.embed_views(views.images)  # (D,)
        timings.embed_seconds = time.perf_counter() - t
        t = time.perf_counter()

        pool = self.pool_size
        depth = max(pool, top_k * catalog.index.max_references_per_item)
        ref_scores, ref_ids = catalog.index.search(embedding, depth, request.candidate_item_ids)
        ranking = rank_items(ref_scores, ref_ids, catalog.index.item_of_reference)
        timings.search_seconds = time.perf_counter() - t
        t = time.perf_counter()

        scores_2d = [score for _, _, score in ranking]
        gate_probability = None
        if catalog.gate is not None:
            features = gate_input(catalog.gate.input_kind, embedding, scores_2d)
            gate_probability = catalog.gate.probability(features)
        if request.policy is RerankPolicy.ALWAYS:
            fire = True
        elif request.policy is RerankPolicy.AUTO and catalog.gate is not None:
            fire = gate_probability >= catalog.gate.threshold
        else:
            fire = False
        timings.gate_seconds = time.perf_counter() - t
        t = time.perf_counter()

        geometric: dict[int, float] = {}
        degraded_reason = ""
        if cancelled is not None and cancelled.is_set():
            raise CancelledError("the call was cancelled")
        if fire and len(ref_ids):
            geometric, degraded_reason = self._rerank(views, ref_ids[:pool], request.deadline)
        timings.rerank_seconds = time.perf_counter() - t

        matches = self._merge(ranking, ref_scores, ref_ids, geometric, top_k)
        timings.total_seconds = time.perf_counter() - start
        return Identification(
            matches=matches,
            reranked=bool(geometric),
            gate_probability=gate_probability,
            degraded=bool(degraded_reason),
            degraded_reason=degraded_reason,
            catalog_version=catalog.version,
            timings=timings,
            embedding=embedding,
            ranking_2d=[item for item, _, _ in ranking],
            scores_2d=scores_2d,
            pool_items=len({catalog.index.item_of_reference[r] for r in ref_ids[:pool].tolist()}),
        )

    def _rerank(
        self, views: QueryViews, pool_ids: np.ndarray, deadline: float | None
    ) -> tuple[dict[int, float], str]:
        """Geometric scores per reference id, or ({}, reason) when the answer must fall back to 2D."""
        timeout = None
        if deadline is not None:
            timeout = deadline - time.monotonic()
            if timeout < self.settings.min_rerank_seconds:
                return {}, "deadline"
        try:
            scores = self.reranker.rerank(self.catalog.version, views, pool_ids.tolist(), timeout)
        except RerankFailedError as exc:
            log.warning("re-ranking failed, answering with the 2D ranking: %s", exc)
            return {}, exc.reason
        except CatalogMismatchError as exc:
            log.warning("re-ranker serves another catalog, answering with the 2D ranking: %s", exc)
            return {}, "catalog_mismatch"
        return dict(zip(pool_ids.tolist(), np.asarray(scores, float).tolist(), strict=True)), ""

    def _merge(
        self,
        ranking: list[tuple[str, int, float]],
        ref_scores: np.ndarray,
        ref_ids: np.ndarray,
        geometric: dict[int, float],
        top_k: int,
    ) -> list[Match]:
        """Order items by fused score (1-w)*s2d + w*geo over their references; ties keep the 2D order."""
        w = self.catalog.fusion_weight if geometric else 0.0
        best: dict[str, tuple[float, int, float | None]] = {}
        for score, ref in zip(ref_scores.tolist(), ref_ids.tolist(), strict=True):
            geo = geometric.get(ref)
            fused = (1 - w) * score + w * (geo or 0.0)
            item = self.catalog.index.item_of_reference[ref]
            if item not in best or fused > best[item][0]:
                best[item] = (fused, ref, geo)
        order = sorted(range(len(ranking)), key=lambda r: -best[ranking[r][0]][0])  # stable: 2D order on ties
        matches = []
        for rank_2d in order[:top_k]:
            item, _, score_2d = ranking[rank_2d]
            fused, ref, geo = best[item]
            matches.append(Match(item, fused, score_2d, geo, rank_2d + 1, self.catalog.store.names[ref]))
        return matches
