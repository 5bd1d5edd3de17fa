"""One pass of evidence per query, which the ablation, gate training, the calibrator and the report
re-order instead of re-running the engine.

For every query we embed once, search the (global or container) gallery once,
and compute the geometric score of each (query, reference) pair once, for the
2D top ``geo_depth`` references, or for every reference when the gallery is
small enough for the ablation's "geometric only" row to cover it.

Stage one, the gate decision, stage two and the orderings are the engine's own
(``IdentifyCatalog.stage_one``, ``gate_decision``, ``roboeye.rerank.score_stage_two``,
``roboeye.ranking.rank_items``), so an answer ranked from the evidence is what serving
would answer with those settings.

Legend: R references searched for a query, G references with a geometric score.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from indexer.csv_files import LabelledQuery
from indexer.evaluate import EVAL_TOP_K, Galleries
from roboeye.answers import RerankPolicy
from roboeye.identify import IdentifyCatalog, StageOne, gate_decision, words_only
from roboeye.images import ImageLimits, decode_image
from roboeye.ranking import Fusion, RankedItem, rank_items, verified
from roboeye.rerank import RerankCatalog, score_stage_two, scorer_takes_features
from roboeye.text import CatalogText, TextMatch, Word

POOL_SIZES = (4, 8, 16, 32, 64)  # the K the ablation sweeps; evidence covers the deepest
GEO_ALL_MAX_REFERENCES = 128  # galleries up to this many references get geometric scores for all of them
GEOMETRIC_ORDER = Fusion("linear", weight=1.0)


@dataclass
class EmbeddedQuery:
    """A query's fused embedding and what decoding and embedding it cost."""

    query: LabelledQuery
    embedding: np.ndarray  # (D,)
    embed_seconds: float
    features: list | None = None  # the views' local features, where the embedder extracts some


@dataclass
class QueryEvidence:
    """Everything the table needs about one query, computed once."""

    query: LabelledQuery
    stage: StageOne  # the whole searched gallery in 2D order
    geo: np.ndarray  # (G,) float32 geometric scores of stage.ref_ids[:G], mean over views
    gate_fired: bool | None  # the bundle gate's AUTO decision (None without a gate)
    gate_probability: float | None
    embed_seconds: float
    search_seconds: float
    gate_seconds: float
    prepare_seconds: float  # geometric per-view preparation (once per query)
    pair_seconds: float  # mean geometric seconds per (query, reference) pair
    words: list[Word] | None = None  # the words read on the views; None: not read
    text: CatalogText | None = None  # the catalog's words they are scored against
    read_seconds: float = 0.0  # reading the views' words (once per query)
    # stage two verifies the pool references within this of the best 2D score where the words are not
    # read (``ranking.verified``): the others' geometric scores count as 0, as serving leaves them
    pool_margin: float | None = None
    _text_by_pool: dict[int, dict[str, TextMatch]] = field(default_factory=dict, repr=False)

    @property
    def truth(self) -> str:
        return self.query.item_id

    def text_evidence(self, item_of_reference: np.ndarray, pool: int) -> dict[str, TextMatch] | None:
        """The text evidence of the items of the 2D top ``pool`` references (None: words not read)."""
        if self.words is None or self.text is None or pool <= 0:
            return None
        if pool not in self._text_by_pool:
            items = list(dict.fromkeys(item_of_reference[r] for r in self.ref_ids[:pool].tolist()))
            self._text_by_pool[pool] = self.text.score(self.words, items)
        return self._text_by_pool[pool]

    @property
    def ref_ids(self) -> np.ndarray:
        return self.stage.ref_ids

    @property
    def ref_scores(self) -> np.ndarray:
        return self.stage.ref_scores


def _decode(query: LabelledQuery) -> list[np.ndarray]:
    limits = ImageLimits()  # what IdentifySettings uses by default
    return [
        decode_image(p.read_bytes(), limits, f"query {query.query_id} ({p.name}): view {i + 1}")
        for i, p in enumerate(query.images)
    ]


def ranked_depth(catalog: IdentifyCatalog) -> int:
    """References searched for a query's 2D ranking: enough for its first EVAL_TOP_K items (what
    ``eval`` scores MRR over), not the whole of a large catalog."""
    return min(catalog.index.index.ntotal, EVAL_TOP_K * catalog.index.max_references_per_item)


def _embed(catalog: IdentifyCatalog, query: LabelledQuery, images: list[np.ndarray]) -> EmbeddedQuery:
    t = time.perf_counter()
    embedding, features = catalog.embedder.embed_queries_and_features([images])[0]
    return EmbeddedQuery(query, embedding, time.perf_counter() - t, features)


def embed_queries(
    catalog: IdentifyCatalog, queries: Sequence[LabelledQuery], progress: Callable[[str], None] | None = None
) -> list[EmbeddedQuery]:
    """Decode and embed every query once."""
    embedded, start = [], time.perf_counter()
    for n, query in enumerate(queries, start=1):
        embedded.append(_embed(catalog, query, _decode(query)))
        if progress and (n % 100 == 0 or n == len(queries)):
            progress(f"embedded {n}/{len(queries)} queries ({time.perf_counter() - start:.0f} s)")
    return embedded


def collect_evidence(
    catalog: IdentifyCatalog,
    rerank: RerankCatalog,
    queries: Sequence[LabelledQuery] | Sequence[EmbeddedQuery],
    geo_depth: int = max(POOL_SIZES),
    galleries: Galleries | None = None,
    geo_all_max: int = GEO_ALL_MAX_REFERENCES,
    progress: Callable[[str], None] | None = None,
) -> list[QueryEvidence]:
    """Search and geometrically score each query once (see the module docstring for the depth).

    ``queries`` may come embedded already (``embed_queries``, or re-weighted embeddings of them);
    their views are then decoded only if the scorer cannot use the embedder's local features.
    """
    scorer = rerank.scorer
    total = catalog.index.index.ntotal
    search_depth = total if total <= geo_all_max else max(geo_depth, ranked_depth(catalog))
    evidence = []
    start = time.perf_counter()
    for n, entry in enumerate(queries, start=1):
        images = None
        if isinstance(entry, LabelledQuery):
            images = _decode(entry)
            entry = _embed(catalog, entry, images)
        query, embedding = entry.query, entry.embedding
        t = time.perf_counter()
        stage = catalog.stage_one(embedding, search_depth, (galleries or {}).get(query.query_id, ()))
        search_seconds = time.perf_counter() - t
        t = time.perf_counter()
        fired, probability = gate_decision(catalog.gate, stage, RerankPolicy.AUTO)
        words_needed = catalog.words_needed(stage)
        gate_seconds = time.perf_counter() - t
        ids = stage.ref_ids
        depth = len(ids) if len(ids) <= geo_all_max else min(geo_depth, len(ids))
        read_text = words_needed and rerank.can_read  # as serving asks the re-ranker to
        if images is None and (read_text or not scorer_takes_features(scorer, entry.features)):
            images = _decode(query)
        views = images if images is not None else [None] * len(entry.features)
        scores = score_stage_two(rerank, views, ids[:depth].tolist(), entry.features, read_text)
        evidence.append(
            QueryEvidence(
                query, stage, scores.geometric, fired if catalog.gate is not None else None, probability,
                entry.embed_seconds, search_seconds, gate_seconds, scores.prepare_seconds,
                scores.pair_seconds / max(depth, 1), scores.words, rerank.text, scores.read_seconds,
            )
        )  # fmt: skip
        if progress and (n % 50 == 0 or n == len(queries)):
            progress(f"evidence for {n}/{len(queries)} queries ({time.perf_counter() - start:.0f} s)")
    return evidence


def ranking(
    ev: QueryEvidence, item_of_reference: np.ndarray, pool: int = 0, fusion: Fusion | None = None
) -> list[str]:
    """Items in the order the engine answers when the 2D top ``pool`` references are re-ranked.

    ``pool`` = 0 is the 2D order; ``fusion`` defaults to the geometric order within the pool.
    """
    return [item.item_id for item in answer_items(ev, item_of_reference, pool, fusion or GEOMETRIC_ORDER)]


def answer_items(
    ev: QueryEvidence, item_of_reference: np.ndarray, pool: int, fusion: Fusion
) -> list[RankedItem]:
    """The engine's answer to the query when the 2D top ``pool`` references are re-ranked by ``fusion``
    (0: the 2D answer), with the pool items' text evidence where the words were read."""
    if pool > len(ev.geo) and pool < len(ev.ref_ids):
        raise ValueError(f"pool {pool} is deeper than the {len(ev.geo)} geometric scores collected")
    text = ev.text_evidence(item_of_reference, pool)
    geo = verified_geo(ev)[:pool]
    return rank_items(ev.ref_scores, ev.ref_ids, item_of_reference, geo, fusion, text, ev.text)


def served_answer(
    ev: QueryEvidence, item_of_reference: np.ndarray, pool: int, fusion: Fusion, reranked: bool
) -> list[RankedItem]:
    """The answer serving gives (``IdentifyCatalog.finish``): re-ranked by ``fusion`` over the 2D top
    ``pool`` references, or, where the gate held, the 2D order, with the words' evidence at
    ``fusion``'s text weight where they were read (``words_only``)."""
    if reranked:
        return answer_items(ev, item_of_reference, pool, fusion)
    if ev.words is not None:
        return answer_items(ev, item_of_reference, pool, words_only(fusion))
    return answer_items(ev, item_of_reference, 0, fusion)


def verified_geo_mask(ev: QueryEvidence, pool: int) -> np.ndarray:
    """(pool,) bool: which of the 2D top ``pool`` references stage two verifies for this query (all
    where the words are read or ``ev.pool_margin`` is None)."""
    margin = None if ev.words is not None else ev.pool_margin
    return verified(ev.ref_scores[:pool], margin)


def verified_geo(ev: QueryEvidence) -> np.ndarray:
    """(G,) the geometric scores stage two gives: 0 for the references it leaves unverified."""
    return np.where(verified_geo_mask(ev, len(ev.geo)), ev.geo, 0.0).astype(np.float32)


def with_pool_margin(evidence: Sequence[QueryEvidence], margin: float | None) -> list[QueryEvidence]:
    """The evidence as stage two with ``margin`` gives it."""
    return [replace(ev, pool_margin=margin) for ev in evidence]


def in_catalog_evidence(
    all_evidence: Sequence[QueryEvidence], item_of_reference: np.ndarray
) -> list[QueryEvidence]:
    """The evidence of queries whose item is in the catalog: only they count for the ranking figures and
    teach K, fusion and the gate (the others count for the open-set figures and the calibrator)."""
    catalog_items = set(item_of_reference.tolist())
    evidence = [e for e in all_evidence if e.truth in catalog_items]
    if not evidence:
        raise ValueError("none of the queries' items is in the catalog")
    return evidence


def verified_pairs(ev: QueryEvidence, pool: int) -> int:
    """How many of the 2D top ``pool`` references stage two scores for this query."""
    return int(verified_geo_mask(ev, min(pool, len(ev.geo))).sum())
