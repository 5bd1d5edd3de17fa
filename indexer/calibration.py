"""What gate training chooses from calibration evidence before it trains the gate.

Calibration queries must have 2D errors like production's: photos from another
capture session than the embedder's training photos (``roboeye protocol`` writes
them as ``queries_calib.csv``). From them, in this order:

1. stage one's part weights (``cnn_vlad``'s CNN weight and its VLAD part's colour weight,
   searched together on the grid of their candidates): the grid's best 2D Recall@1 (then MRR,
   then the stated weights). A mixing weight's stated value is no safer than its neighbours
   (the best weight moves with the photos: 0.75 on grocery, 0.5 on eth80), so it gets no
   benefit of the doubt; the record says whether the choice beats it beyond chance;
2. the pool size K and the fusion (linear weights, the geometric order, reciprocal
   rank fusion, a learned re-scorer judged out of fold), by ALWAYS Recall@1. The
   stated setting holds unless a candidate beats it by more than chance (``beats``: a
   paired sign test over the queries where the two differ), since re-ranking can break
   many answers that stage one got right and a few dozen calibration queries rank the
   grid's neighbours by noise (``beyond_chance_best``);
3. where the words were read, the text evidence's weight at that K and fusion (``with_text``):
   kept where the words tell the queries' items from their siblings beyond chance
   (``sibling_order``) and cost no calibration query's top answer overall. The words only act
   between siblings, so that is the question to ask of them: a sign test over the top answers
   would see only the few 2D errors among siblings (5 of 43 Packages calibration photos), where
   the words' verdicts on siblings are more (16 right to 2 wrong on the same photos); then
4. whether the evidence can teach a gate at all (``cannot_teach``), and the share of
   them a fallback fires on so that a fire budget holds in production
   (``budgeted_share``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from indexer.evaluate import (
    ONE_SIDED_5_PERCENT,
    Galleries,
    beats,
    beyond_chance,
    mean_reciprocal_rank,
    recall_at_k,
)
from indexer.evidence import (
    EmbeddedQuery,
    QueryEvidence,
    ranked_depth,
    ranking,
    verified_geo_mask,
    verified_pairs,
    with_pool_margin,
)
from roboeye.catalog import CatalogIndex, build_flat_index
from roboeye.identify import IdentifyCatalog
from roboeye.ranking import Fusion, item_features, rank_items, sigmoid


def beyond_chance_best(
    hits: Sequence[np.ndarray], at_default: int, key: Callable[[int], Any]
) -> tuple[int, bool]:
    """The grid point that ``key`` ranks first among the default (index ``at_default``) and those
    whose top answers (``hits``: (Q,) bool per point) beat its beyond chance; whether the default held
    because none did."""
    winners = [i for i in range(len(hits)) if beats(hits[i], hits[at_default])]
    return max(winners or [at_default], key=key), not winners


def top1_of(rankings: Sequence[list[str]], truths: Sequence[str]) -> np.ndarray:
    """(Q,) whether each ranking's first item is its query's truth."""
    return np.array([r[:1] == [t] for r, t in zip(rankings, truths, strict=True)], bool)


# ---------------------------------------------------------------- stage one's part weights


@dataclass(frozen=True)
class PartWeightChoice:
    weights: dict[str, float]
    recall_at_1: float
    mrr: float


@dataclass(frozen=True)
class PartWeightSearch:
    chosen: PartWeightChoice
    grid: list[PartWeightChoice]  # every point of the grid, the stated weights among them
    stated: dict[str, float]  # the embedder's weights before the search
    beyond_chance: bool  # the chosen weights beat the stated ones beyond chance (False: they are them)


def reweight_catalog(
    catalog: IdentifyCatalog, weights: dict[str, float], same_index_kind: bool = True
) -> tuple[IdentifyCatalog, Any]:
    """The catalog with other part weights (same fitted parts, index vectors converted), and the
    map that converts query embeddings the same way. ``same_index_kind`` False: an exact index, to
    compare candidates (exact search is what a compressed index approximates, and it needs no
    training)."""
    embedder, convert = catalog.embedder.reweighted(weights)
    vectors = convert(catalog.index.vectors())
    if same_index_kind:
        index = catalog.index.rebuilt(vectors)
    else:
        index = CatalogIndex(build_flat_index(vectors), list(catalog.index.item_of_reference))
    return replace(catalog, embedder=embedder, index=index), convert


def two_d_rankings(
    catalog: IdentifyCatalog, embedded: Sequence[EmbeddedQuery], galleries: Galleries | None = None
) -> list[list[str]]:
    """Each query's items in stage-one order (``ranked_depth`` references)."""
    rankings = []
    for e in embedded:
        candidates = (galleries or {}).get(e.query.query_id, ())
        stage = catalog.stage_one(e.embedding, ranked_depth(catalog), candidates)
        rankings.append([item.item_id for item in stage.items])
    return rankings


def part_weight_rankings(
    catalog: IdentifyCatalog, embedded: Sequence[EmbeddedQuery], galleries: Galleries | None = None
) -> list[tuple[dict[str, float], list[list[str]]]]:
    """(weights, 2D rankings) at each point of the grid: the product of every part weight's
    candidates, each with its current value, less the points that embed like an earlier one (the
    same ``part_blocks``: at ``cnn_weight`` 1 the colour weight is moot); [] when the embedder has
    none to change."""
    parts = catalog.embedder.part_weights()
    if not parts:
        return []
    axes = [
        [(name, v) for v in sorted(set(candidates) | {current})]
        for name, (current, candidates) in parts.items()
    ]
    out, seen = [], set()
    for point in itertools.product(*axes):
        weights = dict(point)
        blocks = tuple(catalog.embedder.reweighted(weights)[0].part_blocks())
        if blocks in seen:
            continue
        seen.add(blocks)
        candidate, convert = reweight_catalog(catalog, weights, same_index_kind=False)
        queries = [replace(e, embedding=convert(e.embedding)[0]) for e in embedded]
        out.append((weights, two_d_rankings(candidate, queries, galleries)))
    return out


def choose_among_part_weights(
    grid_rankings: Sequence[tuple[dict[str, float], list[list[str]]]],
    truths: Sequence[str],
    current: dict[str, float],
) -> PartWeightSearch:
    """The grid point with the best 2D Recall@1, then MRR, then the ``current`` weights.

    Not held to beat ``current`` beyond chance, as K and the fusion are: over the development
    protocols' reported photos that rule kept the stated 0.5 where calibration's best point was
    also val's best (grocery 81, learned: 0.789 against 0.842; Packages, learned: 0.842 against
    0.860); choosing cost 0.003 on eth80 and nothing on coil100 (README, "Calibration")."""
    grid = [
        PartWeightChoice(weights, recall_at_k(ranked, truths, 1), mean_reciprocal_rank(ranked, truths))
        for weights, ranked in grid_rankings
    ]
    at_current = [c.weights for c in grid].index(current)
    best = max(
        range(len(grid)),
        key=lambda i: (round(grid[i].recall_at_1, 9), round(grid[i].mrr, 9), i == at_current),
    )
    hits = [top1_of(ranked, truths) for _, ranked in grid_rankings]
    return PartWeightSearch(grid[best], grid, current, beats(hits[best], hits[at_current]))


def choose_part_weights(
    catalog: IdentifyCatalog, embedded: Sequence[EmbeddedQuery], galleries: Galleries | None = None
) -> tuple[PartWeightSearch | None, IdentifyCatalog, list[EmbeddedQuery]]:
    """Stage one's part weights on the grid (``choose_among_part_weights``), with the catalog and the
    query embeddings under them (the same objects when the current weights hold). (None, unchanged)
    when nothing is re-weightable."""
    grid_rankings = part_weight_rankings(catalog, embedded, galleries)
    if not grid_rankings:
        return None, catalog, list(embedded)
    current = {name: value for name, (value, _) in catalog.embedder.part_weights().items()}
    search = choose_among_part_weights(grid_rankings, [e.query.item_id for e in embedded], current)
    if search.chosen.weights == current:
        return search, catalog, list(embedded)
    chosen, convert = reweight_catalog(catalog, search.chosen.weights)  # the bundle's index kind, built once
    return search, chosen, [replace(e, embedding=convert(e.embedding)[0]) for e in embedded]


# ---------------------------------------------------------------- K and the fusion

TEXT_WEIGHTS = (0.25, 0.5, 1.0)  # the text evidence's candidate weights, where the words were read


@dataclass(frozen=True)
class RerankChoice:
    pool_size: int
    fusion: Fusion
    recall_at_1: float
    mrr: float
    pool_margin: float | None = None  # chosen after K and the fusion (``choose_pool_margin``)

    def as_dict(self) -> dict[str, Any]:
        return {
            "pool_size": self.pool_size,
            "fusion": self.fusion.describe(),
            "recall_at_1": self.recall_at_1,
            "mrr": self.mrr,
        }


def fit_logistic(
    x: np.ndarray,
    y: np.ndarray,
    l2: float = 1.0,
    iterations: int = 30,
    sample_weight: np.ndarray | None = None,
) -> np.ndarray:
    """L2-regularised logistic regression by Newton's method: (F,) weights then the bias; each row
    counting ``sample_weight`` times (1 without)."""
    design = np.hstack([x, np.ones((len(x), 1))])
    weight = np.ones(len(x)) if sample_weight is None else np.asarray(sample_weight, np.float64)
    w = np.zeros(design.shape[1])
    penalty = np.full(design.shape[1], l2)
    penalty[-1] = 0.0  # the bias is not shrunk
    for _ in range(iterations):
        p = sigmoid(design @ w)
        gradient = design.T @ (weight * (p - y)) + penalty * w
        hessian = design.T @ (design * (weight * p * (1 - p))[:, None]) + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def fit_learned_fusion(
    evidence: Sequence[QueryEvidence], item_of_reference: np.ndarray, pool: int
) -> Fusion | None:
    """The logistic re-scorer of the pool's items (is this the true item?); None without both classes."""
    rows, labels = [], []
    for ev in evidence:
        items = rank_items(ev.ref_scores, ev.ref_ids, item_of_reference, ev.geo[:pool])
        features = item_features(items)
        rows.append(features)
        labels += [item.item_id == ev.truth for item in items[: len(features)]]
    y = np.array(labels, np.float64)
    if not len(y) or y.min() == y.max():
        return None
    coefficients = fit_logistic(np.concatenate(rows), y)
    return Fusion("learned", coefficients=tuple(float(c) for c in coefficients))


def _out_of_fold_learned(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    pool: int,
    folds: int,
    seed: int,
    text_weight: float = 0.0,
) -> list[list[str]] | None:
    """Rankings of each query by a learned re-scorer fitted on the other folds, its text evidence at
    ``text_weight`` (None if one cannot fit)."""
    order = np.random.default_rng(seed).permutation(len(evidence))
    rankings: list[list[str] | None] = [None] * len(evidence)
    for held in np.array_split(order, folds):
        held_set = set(held.tolist())
        fusion = fit_learned_fusion(
            [e for i, e in enumerate(evidence) if i not in held_set], item_of_reference, pool
        )
        if fusion is None:
            return None
        fusion = replace(fusion, text_weight=text_weight)
        for i in held.tolist():
            rankings[i] = ranking(evidence[i], item_of_reference, pool, fusion)
    return rankings  # type: ignore[return-value]


def top1_hits(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    pool: int = 0,
    fusion: Fusion | None = None,
) -> np.ndarray:
    """(Q,) whether each query's top answer is its item, re-ranking the 2D top ``pool`` (0: 2D order)."""
    return top1_of(
        [ranking(e, item_of_reference, pool, fusion) for e in evidence], [e.truth for e in evidence]
    )


def scored_choice(k: int, fusion: Fusion, ranked: list[list[str]], truths: Sequence[str]) -> RerankChoice:
    """(K, fusion) with the Recall@1 and MRR of its ALWAYS rankings ``ranked``."""
    return RerankChoice(k, fusion, recall_at_k(ranked, truths, 1), mean_reciprocal_rank(ranked, truths))


@dataclass(frozen=True)
class RerankSearch:
    choice: RerankChoice  # K, the fusion and its text weight
    grid: list[RerankChoice]  # every candidate scored, the text weights at the chosen K and fusion among them
    default_held: bool  # no K and fusion beat the default beyond chance
    sibling_order: tuple[int, int] | None  # the words' (wins, losses) among siblings; None: none read


def choose_rerank_settings(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    pool_sizes: Sequence[int],
    fusion_weights: Sequence[float],
    default: tuple[int, Fusion],
    learned_folds: int = 4,
    seed: int = 0,
) -> RerankSearch:
    """The (K, fusion) whose ALWAYS ranking has the best Recall@1, then MRR, then the smallest K, among
    ``default`` and the candidates that ``beats`` it, then its text weight (``with_text``).
    Fusions: linear with each weight (1 = geometric order), RRF, and, with ``learned_folds`` >= 2
    and enough queries, the learned re-scorer, judged out of fold and refitted on all."""
    if not evidence or not pool_sizes or not fusion_weights:
        raise ValueError("need queries, pool sizes and fusion weights to choose the re-ranking settings")
    truths = [e.truth for e in evidence]
    grid: list[RerankChoice] = []
    hits: list[np.ndarray] = []

    def add(k: int, fusion: Fusion, ranked: list[list[str]]) -> None:
        grid.append(scored_choice(k, fusion, ranked, truths))
        hits.append(top1_of(ranked, truths))

    def key(i: int) -> tuple[float, float, int]:
        return round(grid[i].recall_at_1, 9), round(grid[i].mrr, 9), -grid[i].pool_size

    for k in sorted(set(pool_sizes)):
        for fusion in [Fusion("linear", weight=w) for w in sorted(set(fusion_weights))] + [Fusion("rrf")]:
            add(k, fusion, [ranking(e, item_of_reference, k, fusion) for e in evidence])
        if learned_folds >= 2 and len(evidence) >= 5 * learned_folds:
            fitted = fit_learned_fusion(evidence, item_of_reference, k)
            ranked = _out_of_fold_learned(evidence, item_of_reference, k, learned_folds, seed)
            if ranked is not None and fitted is not None:
                add(k, fitted, ranked)
    if default not in [(c.pool_size, c.fusion) for c in grid]:  # a grid without the default's K or w
        add(*default, [ranking(e, item_of_reference, *default) for e in evidence])
    at_default = [(c.pool_size, c.fusion) for c in grid].index(default)
    best, held = beyond_chance_best(hits, at_default, key)
    if not any(e.words is not None for e in evidence):
        return RerankSearch(grid[best], grid, held, None)
    choice, weighed, order = with_text(evidence, item_of_reference, grid[best], learned_folds, seed)
    return RerankSearch(choice, grid + weighed, held, order)


def sibling_order(
    evidence: Sequence[QueryEvidence], item_of_reference: np.ndarray, pool: int
) -> tuple[int, int]:
    """(wins, losses) of the words at telling each query's item from its siblings among the items
    of the 2D top ``pool``: a win where the item's text evidence is above every sibling's, a loss
    where a sibling's is above it; ties, and queries without words or without the item and a
    sibling of it in the pool, count neither."""
    wins = losses = 0
    for ev in evidence:
        text = ev.text_evidence(item_of_reference, pool)
        if text is None or ev.text is None or ev.truth not in text:
            continue
        siblings = ev.text.siblings(ev.truth, list(text))
        if siblings:
            own, rival = text[ev.truth].score, max(text[s].score for s in siblings)
            wins, losses = wins + (own > rival), losses + (own < rival)
    return wins, losses


def with_text(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    chosen: RerankChoice,
    learned_folds: int = 4,
    seed: int = 0,
) -> tuple[RerankChoice, list[RerankChoice], tuple[int, int]]:
    """``chosen`` with the text weight of TEXT_WEIGHTS whose ALWAYS ranking has the best Recall@1,
    then MRR, then the smaller weight, where the words tell items from their siblings beyond chance
    (``sibling_order``) and that ranking's Recall@1 is at least ``chosen``'s; else ``chosen``
    as it is. Also each weight's figures, and the words' (wins, losses)."""
    k, fusion = chosen.pool_size, chosen.fusion
    order = sibling_order(evidence, item_of_reference, k)
    if not beyond_chance(*order):
        return chosen, [], order
    truths = [e.truth for e in evidence]
    weighed = []
    for t in TEXT_WEIGHTS:
        with_weight = replace(fusion, text_weight=t)
        ranked = (
            _out_of_fold_learned(evidence, item_of_reference, k, learned_folds, seed, t)
            if fusion.kind == "learned"
            else [ranking(e, item_of_reference, k, with_weight) for e in evidence]
        )
        if ranked is not None:
            weighed.append(scored_choice(k, with_weight, ranked, truths))
    best = max(
        weighed,
        key=lambda c: (round(c.recall_at_1, 9), round(c.mrr, 9), -c.fusion.text_weight),
        default=None,
    )
    if best is None or round(best.recall_at_1, 9) < round(chosen.recall_at_1, 9):
        return chosen, weighed, order
    return best, weighed, order


@dataclass(frozen=True)
class MarginChoice:
    margin: float | None  # None: every pool reference verified
    recall_at_1: float  # ALWAYS, at the chosen K and fusion
    mean_pairs: float  # references verified per query
    lost: int  # queries right with the whole pool verified, wrong at this margin
    out_of_reach: int  # 2D errors whose item the pool holds, left unverified at this margin


def truth_in_reach(ev: QueryEvidence, item_of_reference: np.ndarray, pool: int) -> bool:
    """Whether stage two verifies one of the true item's references among the 2D top ``pool``."""
    refs = ev.ref_ids[: min(pool, len(ev.geo))]
    checked = verified_geo_mask(ev, len(refs))
    return any(item_of_reference[r] == ev.truth for r in refs[checked].tolist())


def choose_pool_margin(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    choice: RerankChoice,
    margins: Sequence[float],
) -> tuple[float | None, list[MarginChoice]]:
    """The smallest margin at which, with ``choice``, every 2D error whose item the pool holds stays
    in stage two's reach and ALWAYS keeps every query right that it gets right with the whole pool
    verified; and every candidate's figures (the whole pool last). None where no margin qualifies or
    2D makes no such error to judge one by. A margin saves pairs and cannot add right answers beyond
    chance, so it is kept on losing nothing, not on a gain."""
    k, fusion = choice.pool_size, choice.fusion
    whole_pool = with_pool_margin(evidence, None)
    whole = top1_hits(whole_pool, item_of_reference, k, fusion)
    errors = [
        i for i, ev in enumerate(whole_pool)
        if ranking(ev, item_of_reference)[:1] != [ev.truth] and truth_in_reach(ev, item_of_reference, k)
    ]  # fmt: skip

    def measured(margin: float | None) -> MarginChoice:
        at = with_pool_margin(evidence, margin)
        hits = top1_hits(at, item_of_reference, k, fusion)
        pairs = float(np.mean([verified_pairs(e, k) for e in at]))
        out = sum(not truth_in_reach(at[i], item_of_reference, k) for i in errors)
        return MarginChoice(margin, float(hits.mean()), pairs, int((whole & ~hits).sum()), out)

    grid = [measured(m) for m in sorted(set(margins))] + [measured(None)]
    chosen = next((c.margin for c in grid if not c.lost and not c.out_of_reach), None)
    return (chosen if errors else None), grid


def cannot_teach(
    hit_2d: np.ndarray, hit_after: np.ndarray, max_recall: float, min_changed: int
) -> tuple[bool, str]:
    """(too easy, why) evidence whose top answers are right in ``hit_2d`` (2D) and ``hit_after``
    (re-ranked with the chosen settings; ``top1_hits``) cannot teach a gate ("" when it can). Too easy:
    its 2D Recall@1 is ``max_recall`` or more, so it cannot choose K and the fusion either. Otherwise
    re-ranking may change the top answer's correctness on fewer than ``min_changed`` queries."""
    if hit_2d.mean() >= max_recall:
        return True, (
            f"2D Recall@1 is {hit_2d.mean():.3f} on these queries: they look like the photos the embedder "
            "learned from, not like production's (give calibration photos from another capture session)"
        )
    changed = int((hit_2d != hit_after).sum())
    if changed < min_changed:
        return False, (
            f"re-ranking changes the top answer's correctness on only {changed} of {len(hit_2d)} "
            f"queries (at least {min_changed} are needed to learn when it helps)"
        )
    return False, ""


def budgeted_share(budget: float, queries: int, z: float = ONE_SIDED_5_PERCENT) -> float:
    """The share of ``queries`` calibration queries to fire on so that the fire rate on production's
    stays within ``budget`` beyond chance: the budget less ``z`` standard errors of a share measured on
    that many queries (43 queries, budget 0.5: 0.375), never below 0."""
    if not 0.0 <= budget <= 1.0 or queries < 1:
        raise ValueError(f"need a budget in [0, 1] and at least one query, got {budget} and {queries}")
    return max(0.0, budget - z * math.sqrt(budget * (1.0 - budget) / queries))
