"""Stage one and the gate as a domain object: decode, embed, search, gate, re-rank when it helps, merge.

``IdentifyEngine.identify`` = ``stage_one`` (embed and search), ``gate_decision``
and ``finish`` (fuse the geometric scores, ``roboeye.ranking``). The embed_gate
service and ``roboeye eval`` call ``identify``; the ablation and gate training call
the same three steps on their own evidence, so every figure comes from one path.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from roboeye.answers import (
    Identification,
    IdentifyRequest,
    Match,
    RerankPolicy,
    StageTimings,
    StageTwoScores,
    Verdict,
)
from roboeye.backends import GlobalEmbedder
from roboeye.bundle import Manifest, read_manifest
from roboeye.catalog import (
    CatalogIndex,
    ReferenceStore,
    load_catalog_text,
    load_embedder,
    load_index,
    load_reference_store,
)
from roboeye.confidence import MAX_LISTED, Assessment, Calibrator
from roboeye.errors import CancelledError, CatalogMismatchError, InvalidInputError, RerankFailedError
from roboeye.gate import GATE_FILE, MarginRule, TrainedGate, gate_input
from roboeye.images import ImageLimits, decode_views
from roboeye.ranking import Fusion, RankedItem, rank_items, verified
from roboeye.rerank import QueryViews, Reranker
from roboeye.text import CatalogText

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IdentifySettings:
    limits: ImageLimits = ImageLimits()
    max_views: int = 3
    default_top_k: int = 5
    max_top_k: int = 100
    min_rerank_seconds: float = 0.05  # skip re-ranking (degraded) when less time than this is left



@dataclass
class StageOne:
    """One query after stage one: its embedding and the searched references and items in 2D order."""

    embedding: np.ndarray  # (D,)
    ref_scores: np.ndarray  # (R,) float32, descending
    ref_ids: np.ndarray  # (R,) int64
    items: list[RankedItem]  # the items of those references, 2D order

    @property
    def scores_2d(self) -> list[float]:
        return [item.score_2d for item in self.items]


def siblings_in_contention(text: CatalogText | None, items: Sequence[RankedItem]) -> list[str]:
    """The items among the first MAX_LISTED after the top one that share words with it (the same
    brand or kind: what only the printed words may tell apart); [] without catalog words."""
    if text is None or not items:
        return []
    return text.siblings(items[0].item_id, [i.item_id for i in items[1:MAX_LISTED]])


def top_told_by_words(text: CatalogText | None, items: Sequence[RankedItem]) -> bool:
    """Whether the top item is told from the catalog by its printed words
    (``CatalogText.told_by_words``): it is IDENTIFIED only where some of them are seen on the query."""
    return text is not None and bool(items) and text.told_by_words(items[0].item_id)


def words_only(fusion: Fusion) -> Fusion:
    """The fusion of an answer whose stage two ran for the words alone: the 2D order, the text
    evidence at ``fusion``'s weight."""
    return Fusion("linear", weight=0.0, text_weight=fusion.text_weight)


def gate_decision(
    gate: TrainedGate | MarginRule | None, stage: StageOne, policy: RerankPolicy
) -> tuple[bool, float | None]:
    """(re-rank?, gate probability): ALWAYS and NEVER override; AUTO without a gate never re-ranks.

    The probability is the learned gate's; the label-free margin rule gives none.
    """
    fire, probability = False, None
    if isinstance(gate, TrainedGate):
        fire, probability = gate.fires(gate_input(gate.input_kind, stage.embedding, stage.scores_2d))
    elif isinstance(gate, MarginRule):
        fire = gate.fires(stage.scores_2d)[0]
    if policy is RerankPolicy.ALWAYS:
        fire = True
    elif policy is RerankPolicy.NEVER or gate is None:
        fire = False
    return fire, probability


def load_gate(manifest: Manifest, embedding_dim: int) -> TrainedGate | MarginRule | None:
    """The learned gate (``gate.pt``), the margin rule recorded in the manifest, or None."""
    gate = manifest.content.gate
    if gate is None:
        return None
    if gate.kind == "learned":
        return TrainedGate.load(manifest.file(GATE_FILE), embedding_dim)
    return MarginRule(gate.max_margin, dict(gate.stats))


@dataclass
class IdentifyCatalog:
    """One catalog version as the embed-gate has loaded it from its bundle (the version directory
    on disk): stage one, the gate and the calibrator."""

    manifest: Manifest
    embedder: GlobalEmbedder
    index: CatalogIndex
    store: ReferenceStore
    gate: TrainedGate | MarginRule | None
    fusion: Fusion
    calibrator: Calibrator | None = None  # the answer's confidence and verdict; None: UNSPECIFIED
    text: CatalogText | None = None  # the items' words; None: the catalog knows none

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def pool_size(self) -> int:
        return self.manifest.content.rerank.pool_size

    @property
    def pool_margin(self) -> float | None:
        return self.manifest.content.rerank.pool_margin

    @classmethod
    def load(cls, path: Path | str) -> IdentifyCatalog:
        manifest = read_manifest(path)
        store = load_reference_store(manifest, with_features=False)
        embedder = load_embedder(manifest)
        gate = load_gate(manifest, embedder.dim)
        fusion = Fusion.from_dict(manifest.content.rerank.fusion)
        calibrator = Calibrator.from_manifest(manifest.content.confidence)
        index = load_index(manifest, store.item_ids)
        text = load_catalog_text(manifest)
        return cls(manifest, embedder, index, store, gate, fusion, calibrator, text)

    @property
    def reads_words(self) -> bool:
        """Whether stage two can read a query's words against the items' (a reader and words)."""
        text = self.manifest.content.text
        return self.text is not None and text is not None and text.reader is not None

    def words_needed(self, stage: StageOne) -> bool:
        """Whether stage two should read the query's words: the bundle reads words, and stage one's
        top item is told by its printed words (``top_told_by_words``) or its first items include siblings
        that only the words may tell apart (``siblings_in_contention``)."""
        items = stage.items
        return self.reads_words and (
            top_told_by_words(self.text, items) or bool(siblings_in_contention(self.text, items))
        )

    def stage_one(self, embedding: np.ndarray, depth: int, candidate_items: Sequence[str] = ()) -> StageOne:
        """Search the ``depth`` nearest references (of the candidate items only, if any)."""
        ref_scores, ref_ids = self.index.search(embedding, depth, candidate_items)
        items = rank_items(ref_scores, ref_ids, self.index.item_of_reference)
        return StageOne(embedding, ref_scores, ref_ids, items)

    def finish(
        self, stage: StageOne, scores: StageTwoScores | None, reranked: bool = True
    ) -> list[RankedItem]:
        """The answer order: stage one's items re-ordered by the bundle's fusion of stage two's
        ``scores`` of its first G references (None: the 2D order). ``reranked`` False: stage two ran
        for the words alone (the gate held), so the geometry does not re-order (``words_only``)."""
        item_of_reference = self.index.item_of_reference
        if scores is None:
            return rank_items(stage.ref_scores, stage.ref_ids, item_of_reference)
        fusion = self.fusion if reranked else words_only(self.fusion)
        return rank_items(
            stage.ref_scores, stage.ref_ids, item_of_reference, scores.geometric, fusion, scores.text,
            self.text,
        )  # fmt: skip

    def assess(
        self, items: Sequence[RankedItem], reranked: bool, min_confidence: float | None = None
    ) -> Assessment:
        """The verdict on ``finish``'s answer (UNSPECIFIED, no confidence, without a calibrator)."""
        if self.calibrator is None:
            return Assessment()
        text = self.text if self.reads_words else None
        similarity = self.index.sibling_similarity
        return self.calibrator.assess(
            items, reranked, similarity, min_confidence, siblings_in_contention(text, items),
            top_told_by_words(text, items),
        )  # fmt: skip


class IdentifyEngine:
    def __init__(
        self, catalog: IdentifyCatalog, reranker: Reranker, settings: IdentifySettings | None = None
    ) -> None:
        self.catalog = catalog
        self.reranker = reranker
        self.settings = settings or IdentifySettings()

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
        if request.min_confidence is not None and not 0.0 <= request.min_confidence <= 1.0:
            raise InvalidInputError(
                f"min_confidence is {request.min_confidence}, it must be in [0, 1] (unset = the bundle's)"
            )
        self.catalog.index.check_candidates(request.candidate_item_ids)  # before any decode or embed
        return request.top_k or s.default_top_k

    def decode(self, request: IdentifyRequest) -> QueryViews:
        images = decode_views(request.views, self.settings.limits, request.deadline)
        return QueryViews(list(request.views), images)

    def identify(
        self,
        request: IdentifyRequest,
        embed: Callable[[list[np.ndarray]], tuple[np.ndarray, list | None]] | None = None,
        cancelled: threading.Event | None = None,
    ) -> Identification:
        """Answer one request. ``embed`` replaces the direct embedder call (the service batches it):
        one query's views -> (embedding, their local features or None), as ``embed_queries_and_features``;
        ``cancelled`` set by the caller stops the work before re-ranking."""
        start = time.perf_counter()
        timings = StageTimings()
        top_k = self.validate(request)
        catalog = self.catalog

        views = self.decode(request)
        t = time.perf_counter()
        timings.decode_seconds = t - start

        if embed is None:
            embedding, views.features = catalog.embedder.embed_queries_and_features([views.images])[0]
        else:
            embedding, views.features = embed(views.images)  # (D,), S local features or None
        timings.embed_seconds = time.perf_counter() - t
        t = time.perf_counter()

        pool = catalog.pool_size
        # enough references for the answer's top_k items and for the calibrator's leads over the others
        depth = max(pool, max(top_k, MAX_LISTED + 1) * catalog.index.max_references_per_item)
        stage = catalog.stage_one(embedding, depth, request.candidate_item_ids)
        timings.search_seconds = time.perf_counter() - t
        t = time.perf_counter()

        fire, gate_probability = gate_decision(catalog.gate, stage, request.policy)
        # stage two also runs, for the words alone, where siblings are in contention and the gate held
        words_needed = request.policy is not RerankPolicy.NEVER and catalog.words_needed(stage)
        timings.gate_seconds = time.perf_counter() - t
        t = time.perf_counter()

        scores, degraded_reason, checked = None, "", np.zeros(0, bool)
        if cancelled is not None and cancelled.is_set():
            raise CancelledError("the call was cancelled")
        if (fire or words_needed) and len(stage.ref_ids):
            pool_ids = stage.ref_ids[:pool]
            # the words are read against the whole pool; geometry alone checks those within the margin
            checked = verified(stage.ref_scores[:pool], None if words_needed else catalog.pool_margin)
            scores, degraded_reason = self._rerank(views, pool_ids, checked, request.deadline, words_needed)
        timings.rerank_seconds = time.perf_counter() - t

        reranked = fire and scores is not None
        answer = catalog.finish(stage, scores, reranked)
        assessment = catalog.assess(answer, reranked, request.min_confidence)
        matches = [_match(item, catalog.store.names) for item in answer[:top_k]]
        timings.total_seconds = time.perf_counter() - start
        return Identification(
            matches=matches,
            reranked=reranked,
            gate_probability=gate_probability,
            degraded=bool(degraded_reason),
            degraded_reason=degraded_reason,
            catalog_version=catalog.version,
            timings=timings,
            embedding=embedding,
            ranking_2d=[item.item_id for item in stage.items],
            scores_2d=stage.scores_2d,
            pool_items=len({catalog.index.item_of_reference[r] for r in stage.ref_ids[:pool].tolist()}),
            references_verified=int(checked.sum()) if scores is not None else 0,
            verdict=assessment.verdict,
            confidence=assessment.confidence,
            confidence_threshold=assessment.threshold,
            ambiguous_item_ids=assessment.ambiguous_item_ids,
            ambiguity=assessment.ambiguity,
            in_catalog_confidence=assessment.in_catalog,
            another_view_may_settle=(
                assessment.verdict is Verdict.AMBIGUOUS and len(request.views) < self.settings.max_views
            ),
        )

    def _rerank(
        self,
        views: QueryViews,
        pool_ids: np.ndarray,
        checked: np.ndarray,
        deadline: float | None,
        read_text: bool,
    ) -> tuple[StageTwoScores | None, str]:
        """Stage two's scores of the pool (0 for the references not ``checked``), or (None, reason)
        when the answer must fall back to 2D."""
        timeout = None
        if deadline is not None:
            timeout = deadline - time.monotonic()
            if timeout < self.settings.min_rerank_seconds:
                return None, "deadline"
        sent = pool_ids[checked]
        try:
            scores = self.reranker.rerank(self.catalog.version, views, sent.tolist(), timeout, read_text)
        except RerankFailedError as exc:
            log.warning("re-ranking failed, answering with the 2D ranking: %s", exc)
            return None, exc.reason
        except CatalogMismatchError as exc:
            log.warning("re-ranker serves another catalog, answering with the 2D ranking: %s", exc)
            return None, "catalog_mismatch"
        if scores.geometric.shape != (len(sent),):
            shape = scores.geometric.shape
            log.warning("the re-ranker gave %s scores for %d references", shape, len(sent))
            return None, "reranker_error"
        geometric = np.zeros(len(pool_ids), np.float32)
        geometric[checked] = scores.geometric
        return replace(scores, geometric=geometric), ""


def _match(item: RankedItem, names: Sequence[str]) -> Match:
    text = item.text
    return Match(
        item.item_id, item.score, item.score_2d, item.geometric_score, item.rank_2d, names[item.reference],
        text_score=None if text is None else text.score,
        matched_words=[] if text is None else list(text.matched),
        contradicting_words=[] if text is None else list(text.contradicting),
    )
