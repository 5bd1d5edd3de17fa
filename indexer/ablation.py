"""The paper's ablation on real photos, from one pass of evidence per query.

For every query we embed once, search the (global or container) gallery once,
and compute the geometric score of each (query, reference) pair once, for the
2D top ``max(pool sizes)`` references, or for every reference when the gallery
is small enough for the "geometric only" row to cover it. Every row of the
table (2D only; geometric only; re-rank top K by each fusion; gated; the
pool-size sweep) is then a re-ordering of the same numbers, so the whole table
costs about one ALWAYS run at the largest K.

Stage one, the gate decision and the orderings are the engine's own
(``IdentifyBundle.stage_one``, ``gate_decision``, ``roboeye.ranking.rank_items``),
so each row is what serving would answer with those settings.

Legend: R references searched for a query, G references with a geometric score.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from indexer.csv_files import LabelledQuery
from indexer.evaluate import (
    EVAL_TOP_K,
    Galleries,
    beyond_chance,
    mean_reciprocal_rank,
    precision_recall,
    recall_at_k,
)
from roboeye.gate import LABEL_RULES, LabelRule
from roboeye.identification import RerankPolicy
from roboeye.identify import IdentifyBundle, StageOne, gate_decision
from roboeye.images import ImageLimits, decode_image
from roboeye.ranking import Fusion, RankedItem, rank_items
from roboeye.rerank import RerankBundle, score_stage_two, scorer_takes_features
from roboeye.text import CatalogText, TextMatch, Word

POOL_SIZES = (4, 8, 16, 32, 64)
GEO_ALL_MAX_REFERENCES = 128  # galleries up to this many references get geometric scores for all of them
GEOMETRIC_ORDER = Fusion("linear", weight=1.0)
DEFAULT_TEXT_WEIGHT = 0.5  # the ablation's text rows where the bundle gives the words no weight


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
        decode_image(p.read_bytes(), limits, f"{query.query_id} view {i + 1}")
        for i, p in enumerate(query.images)
    ]


def ranked_depth(catalog: IdentifyBundle) -> int:
    """References searched for a query's 2D ranking: enough for its first EVAL_TOP_K items (what
    ``eval`` scores MRR over), not the whole of a large catalog."""
    return min(catalog.index.index.ntotal, EVAL_TOP_K * catalog.index.max_references_per_item)


def _embed(catalog: IdentifyBundle, query: LabelledQuery, images: list[np.ndarray]) -> EmbeddedQuery:
    t = time.perf_counter()
    embedding, features = catalog.embedder.embed_queries_and_features([images])[0]
    return EmbeddedQuery(query, embedding, time.perf_counter() - t, features)


def embed_queries(
    catalog: IdentifyBundle, queries: Sequence[LabelledQuery], progress: Callable[[str], None] | None = None
) -> list[EmbeddedQuery]:
    """Decode and embed every query once."""
    embedded, start = [], time.perf_counter()
    for n, query in enumerate(queries, start=1):
        embedded.append(_embed(catalog, query, _decode(query)))
        if progress and (n % 100 == 0 or n == len(queries)):
            progress(f"embedded {n}/{len(queries)} queries ({time.perf_counter() - start:.0f} s)")
    return embedded


def collect_evidence(
    catalog: IdentifyBundle,
    rerank: RerankBundle,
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
    return rank_items(ev.ref_scores, ev.ref_ids, item_of_reference, ev.geo[:pool], fusion, text)


def pool_items(ev: QueryEvidence, item_of_reference: np.ndarray, pool: int) -> set[str]:
    return {item_of_reference[r] for r in ev.ref_ids[:pool].tolist()}


@dataclass
class AblationRow:
    name: str
    pool: int | None
    recall: tuple[float, float, float]  # Recall@1, @2, @3
    mrr: float
    ceiling: float | None  # stage-one ceiling Recall@K: true item among the pool's items
    fire_rate: float
    seconds_per_query: float  # estimated from the measured per-stage costs
    gate_precision: float | None = None
    gate_recall: float | None = None
    vs_2d: tuple[int, int] | None = None  # (queries whose top answer it made right, made wrong) against 2D
    same_brand_errors: int = 0  # wrong top answers of the true item's brand (``brand_of``)

    @property
    def vs_2d_verdict(self) -> str:
        """Whether the row is "better" or "worse" than 2D by more than chance (``beyond_chance``); "" if
        neither (and on 2D's own row)."""
        if self.vs_2d is None:
            return ""
        fixed, broken = self.vs_2d
        return "better" if beyond_chance(fixed, broken) else "worse" if beyond_chance(broken, fixed) else ""

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {
            "row": self.name,
            "K": self.pool,
            "recall@1": self.recall[0],
            "recall@2": self.recall[1],
            "recall@3": self.recall[2],
            "mrr": self.mrr,
            "ceiling_recall@K": self.ceiling,
            "fire_rate": self.fire_rate,
            "gate_precision": self.gate_precision,
            "gate_recall": self.gate_recall,
            "fixed_vs_2d": None if self.vs_2d is None else self.vs_2d[0],
            "broken_vs_2d": None if self.vs_2d is None else self.vs_2d[1],
            "same_brand_errors": self.same_brand_errors,
            "seconds_per_query": self.seconds_per_query,
        }


@dataclass
class Ablation:
    rows: list[AblationRow]
    queries: int
    gallery: str
    fusion: Fusion
    bundle_pool: int
    label_rule: LabelRule
    rankings: dict[str, list[list[str]]]  # row name -> per-query item rankings (for reports)
    fired: list[bool]  # the gate's decision per query (all False without a gate)

    @property
    def always_name(self) -> str:
        return f"always re-rank top {self.bundle_pool}, {self.fusion.describe()}"


def brand_of(item_id: str) -> str:
    """An item's brand as the ablation counts it: the first word of its id (``Alpro-Vanilla-Soyghurt``)."""
    return re.split(r"[-_ ]", item_id, maxsplit=1)[0].casefold()


def _label(before: list[str], after: list[str], truth: str, rule: LabelRule) -> int:
    return LABEL_RULES[rule](before, after, truth)


def ablation_table(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    fusion: Fusion,
    bundle_pool: int,
    pool_sizes: Sequence[int] = POOL_SIZES,
    label_rule: LabelRule = "mrr",
    gallery: str = "global",
    fusion_weights: Sequence[float] = (),
    other_fusions: Mapping[str, Fusion] | None = None,
    two_d_variants: Mapping[str, list[list[str]]] | None = None,
) -> Ablation:
    """All rows from the evidence; gate precision/recall are against its own labels (``label_rule``).

    Per K: the geometric order and the bundle's fusion; at the bundle's K also linear fusions
    with each of ``fusion_weights``, reciprocal-rank fusion and ``other_fusions`` (name -> fusion).
    ``two_d_variants``: name -> per-query 2D rankings of stage one with other settings (rows
    "2D only, NAME", at the 2D cost).
    """
    if not evidence:
        raise ValueError("no queries to tabulate")
    truths = [e.truth for e in evidence]
    base = np.array([e.embed_seconds + e.search_seconds for e in evidence])
    prep = np.array([e.prepare_seconds for e in evidence])
    pair = np.array([e.pair_seconds for e in evidence])
    gate_cost = np.array([e.gate_seconds for e in evidence])
    read = np.array([e.read_seconds for e in evidence])
    rows: list[AblationRow] = []
    rankings: dict[str, list[list[str]]] = {}

    def add(name: str, ranked: list[list[str]], pool: int | None, fired: np.ndarray, seconds: np.ndarray,
            precision: float | None = None, recall: float | None = None) -> None:  # fmt: skip
        if name in rankings:
            return
        rankings[name] = ranked
        ceiling = None
        if pool is not None:
            ceiling = float(np.mean([e.truth in pool_items(e, item_of_reference, pool) for e in evidence]))
        hits = np.array([r[:1] == [t] for r, t in zip(ranked, truths, strict=True)])
        same_brand = sum(
            1 for r, t in zip(ranked, truths, strict=True) if r[:1] != [t] and brand_of(r[0]) == brand_of(t)
        )
        vs_2d = None
        if rows:  # the first row is 2D's
            vs_2d = (int((hits & ~two_d_hits).sum()), int((~hits & two_d_hits).sum()))
        rows.append(
            AblationRow(
                name, pool, tuple(recall_at_k(ranked, truths, k) for k in (1, 2, 3)),
                mean_reciprocal_rank(ranked, truths), ceiling, float(np.mean(fired)),
                float(np.mean(seconds)), precision, recall, vs_2d, same_brand,
            )
        )  # fmt: skip

    def cost(k: int, f: Fusion = fusion) -> np.ndarray:
        geometric = base + prep + pair * np.array([min(k, len(e.ref_ids)) for e in evidence])
        return geometric + read

    def always(k: int, f: Fusion, name: str | None = None) -> list[list[str]]:
        ranked = [ranking(e, item_of_reference, k, f) for e in evidence]
        add(name or f"always re-rank top {k}, {f.describe()}", ranked, k, every, cost(k, f))
        return ranked

    none, every = np.zeros(len(evidence), bool), np.ones(len(evidence), bool)
    two_d = [ranking(e, item_of_reference) for e in evidence]
    two_d_hits = np.array([r[:1] == [t] for r, t in zip(two_d, truths, strict=True)])
    add("2D only", two_d, None, none, base)
    for label, ranked in (two_d_variants or {}).items():
        add(f"2D only, {label}", ranked, None, none, base)

    all_geo = all(len(e.geo) == len(e.ref_ids) for e in evidence)
    geo_depth = min(len(e.geo) for e in evidence)
    geo_pool = max(len(e.ref_ids) for e in evidence) if all_geo else geo_depth
    name = "geometric only, whole gallery" if all_geo else f"geometric only, 2D top {geo_pool}"
    add(name, [ranking(e, item_of_reference, geo_pool) for e in evidence], geo_pool, every, cost(geo_pool))

    sizes = [k for k in pool_sizes if k <= geo_depth or all_geo]
    fusions = [GEOMETRIC_ORDER, fusion]
    if any(e.words is not None for e in evidence):  # each with and without the words, per K
        weight = fusion.text_weight if fusion.weighs_text else DEFAULT_TEXT_WEIGHT
        fusions = [replace(f, text_weight=t) for f in fusions for t in (0.0, weight)]
    for f in dict.fromkeys(fusions):
        for k in sizes:
            always(k, f)
    k = bundle_pool
    for w in fusion_weights:
        always(k, Fusion("linear", weight=w))
    always(k, Fusion("rrf"))
    for label, f in (other_fusions or {}).items():
        always(k, f, f"always re-rank top {k}, {label}")
    after = always(k, fusion)
    labels = np.array(
        [_label(b, a, t, label_rule) for b, a, t in zip(two_d, after, truths, strict=True)], bool
    )
    oracle = [a if lab else b for a, b, lab in zip(after, two_d, labels, strict=True)]
    fired = none
    if all(e.gate_fired is not None for e in evidence):
        fired = np.array([e.gate_fired for e in evidence])
        gated = [a if f else b for a, b, f in zip(after, two_d, fired, strict=True)]
        precision, recall = precision_recall(fired, labels)
        add(f"gated, top {k} {fusion.describe()}", gated, k, fired,
            base + gate_cost + np.where(fired, cost(k) - base, 0.0), precision, recall)  # fmt: skip
    add(f"oracle gate ({label_rule} labels), top {k} {fusion.describe()}", oracle, k, labels,
        base + np.where(labels, cost(k) - base, 0.0))  # fmt: skip
    return Ablation(rows, len(evidence), gallery, fusion, bundle_pool, label_rule, rankings, fired.tolist())


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_table(ablation: Ablation, title: str = "") -> str:
    """The table ``roboeye eval --ablation`` prints."""
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines += [
        f"{ablation.queries} queries, {ablation.gallery} gallery, bundle K={ablation.bundle_pool}, "
        f"fusion {ablation.fusion.describe()}, gate labels: {ablation.label_rule}; seconds are "
        "per query on this machine, estimated from the measured per-stage costs.",
        "",
        "| configuration | K | R@1 | vs 2D (R@1) | same-brand errors | R@2 | R@3 | MRR | ceiling R@K "
        "| fire rate | gate P | gate R | s/query |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in ablation.rows:
        vs_2d = "-" if r.vs_2d is None else f"+{r.vs_2d[0]} -{r.vs_2d[1]}"
        if r.vs_2d_verdict:
            vs_2d += f", {r.vs_2d_verdict}"
        lines.append(
            f"| {r.name} | {r.pool if r.pool is not None else '-'} "
            f"| {_fmt(r.recall[0])} | {vs_2d} | {r.same_brand_errors} | {_fmt(r.recall[1])} "
            f"| {_fmt(r.recall[2])} | {_fmt(r.mrr)} | {_fmt(r.ceiling)} | {_fmt(r.fire_rate, 2)} "
            f"| {_fmt(r.gate_precision, 2)} | {_fmt(r.gate_recall, 2)} | {_fmt(r.seconds_per_query, 3)} |"
        )
    return "\n".join(lines) + "\n"
