"""``roboeye eval``: Recall@k, MRR, stage-one ceiling, gate fire rate and latency of a policy, and the
open-set figures of the answers' confidence and verdict.

The same loop runs in process (``IdentifyEngine.identify``) or through a live
Identifier service: only the ``identify`` callable differs. Galleries are
global, or per-query containers (a CSV of ``container_id,item_id`` rows, or
random containers of N items that always hold the true item). Queries of items the
catalog does not hold (``roboeye protocol --unknown-share``) count only in the
open-set figures, where they must come back NOT_IN_CATALOG.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from indexer.csv_files import LabelledQuery, read_csv_rows
from indexer.shifts import shift_view
from roboeye.answers import (
    Ambiguity,
    Identification,
    IdentifyRequest,
    RerankPolicy,
    Verdict,
    describe_words,
)
from roboeye.errors import InvalidInputError
from roboeye.gate import reciprocal_rank
from roboeye.identify import IdentifyCatalog, IdentifyEngine, IdentifySettings
from roboeye.rerank import LocalReranker, RerankCatalog, RerankEngine

IdentifyFn = Callable[[IdentifyRequest], Identification]
EVAL_TOP_K = 100  # MRR is computed over this many ranked items
CALIBRATION_BINS = 10  # equal-width confidence bins of the expected calibration error
CURVE_POINTS = 50  # at most this many points of the risk-coverage curve
ONE_SIDED_5_PERCENT = 1.645  # standard deviations: what counts as beyond chance
SAMPLING_DRAWS = 1000  # seeded draws behind the figures of what sampling alone gives
Galleries = Mapping[str, list[str]]  # query_id -> candidate item ids (absent = global gallery)
Shift = tuple[str, int]  # a camera shift's name (indexer.shifts.SHIFTS) and seed


# ---------------------------------------------------------------- metrics on ranked item lists


def recall_at_k(rankings: Sequence[Sequence[str]], truths: Sequence[str], k: int) -> float:
    """Share of queries whose true item is among the first ``k`` ranked items."""
    if len(rankings) != len(truths) or not truths:
        raise ValueError(
            f"need matching non-empty rankings and truths, got {len(rankings)} and {len(truths)}"
        )
    return float(np.mean([t in list(r[:k]) for r, t in zip(rankings, truths, strict=True)]))


def mean_reciprocal_rank(rankings: Sequence[Sequence[str]], truths: Sequence[str]) -> float:
    if len(rankings) != len(truths) or not truths:
        raise ValueError(
            f"need matching non-empty rankings and truths, got {len(rankings)} and {len(truths)}"
        )
    return float(np.mean([reciprocal_rank(list(r), t) for r, t in zip(rankings, truths, strict=True)]))


def beyond_chance(wins: int, losses: int, z: float = ONE_SIDED_5_PERCENT) -> bool:
    """Whether ``wins`` against ``losses`` (of paired queries where exactly one side is right) is more
    than chance: more wins, by at least ``z`` standard deviations of a fair coin's count (the sign
    test's normal approximation)."""
    return wins > losses and wins - losses >= z * math.sqrt(wins + losses)


def beats(hits: np.ndarray, other: np.ndarray, z: float = ONE_SIDED_5_PERCENT) -> bool:
    """Whether the answers right in ``hits`` (bool per query) beat ``other``'s by more than chance."""
    return beyond_chance(int((hits & ~other).sum()), int((~hits & other).sum()), z)


def precision_recall(predicted: Sequence[bool], actual: Sequence[bool]) -> tuple[float, float]:
    """Precision and recall of boolean predictions (0 where undefined)."""
    p, a = np.asarray(predicted, bool), np.asarray(actual, bool)
    hits = float((p & a).sum())
    return hits / max(float(p.sum()), 1.0), hits / max(float(a.sum()), 1.0)


# ---------------------------------------------------------------- confidence and open-set figures


def expected_calibration_error(confidence: Sequence[float], correct: Sequence[bool]) -> float:
    """Mean |confidence - accuracy| over CALIBRATION_BINS equal-width bins, weighted by their answers."""
    p, y = np.asarray(confidence, np.float64), np.asarray(correct, np.float64)
    if len(p) != len(y) or not len(p):
        raise ValueError(f"need matching non-empty confidences and outcomes, got {len(p)} and {len(y)}")
    bins = np.minimum((p * CALIBRATION_BINS).astype(int), CALIBRATION_BINS - 1)
    error = 0.0
    for b in np.unique(bins):
        inside = bins == b
        error += inside.sum() * abs(p[inside].mean() - y[inside].mean())
    return float(error / len(p))


def auroc(scores: Sequence[float], positive: Sequence[bool]) -> float:
    """Area under the ROC curve of ``scores`` separating positives from negatives (ties count half)."""
    s, pos = np.asarray(scores, np.float64), np.asarray(positive, bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if len(s) != len(pos) or not n_pos or not n_neg:
        raise ValueError(f"need both classes, got {n_pos} positives and {n_neg} negatives")
    values, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = ((ends - counts + 1 + ends) / 2)[inverse]  # 1-based ranks, ties averaged
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def calibrated_ece(confidence: Sequence[float], draws: int = SAMPLING_DRAWS, seed: int = 0) -> float:
    """The mean ECE a perfectly calibrated model with these confidences scores on this many answers
    (outcomes drawn with the confidences as probabilities, seeded): what sampling alone gives. On a few
    dozen answers it is near 0.1, so a measured ECE near it cannot tell a calibrator from a calibrated one."""
    p = np.asarray(confidence, np.float64)
    rng = np.random.default_rng(seed)
    return float(np.mean([expected_calibration_error(p, rng.random(len(p)) < p) for _ in range(draws)]))


def _groups_of(groups: np.ndarray, side: np.ndarray) -> list[np.ndarray]:
    """The indices of ``side``'s queries, one array per group."""
    indices = np.nonzero(side)[0]
    _, group = np.unique(groups[indices], return_inverse=True)
    return np.split(indices[np.argsort(group, kind="stable")], np.cumsum(np.bincount(group))[:-1])


def auroc_interval(
    scores: Sequence[float],
    positive: Sequence[bool],
    groups: Sequence[str] | None = None,
    draws: int = SAMPLING_DRAWS,
    seed: int = 0,
) -> tuple[float, float]:
    """The 5th and 95th percentiles of ``auroc`` over bootstrap resamples of the ``groups`` (default:
    each query its own), positives' and negatives' apart, so each resample keeps both. Resample the
    queries' items: the photos of one item are alike, and a few unknown items decide the AUROC."""
    s, pos = np.asarray(scores, np.float64), np.asarray(positive, bool)
    if pos.all() or not pos.any():
        raise ValueError(
            f"need both classes, got {int(pos.sum())} positives and {int((~pos).sum())} negatives"
        )
    g = np.arange(len(s)) if groups is None else np.asarray(groups)
    sides = [_groups_of(g, pos), _groups_of(g, ~pos)]
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(draws):
        picked = [
            np.concatenate([side[i] for i in rng.integers(len(side), size=len(side))]) for side in sides
        ]
        labels = np.r_[np.ones(len(picked[0]), bool), np.zeros(len(picked[1]), bool)]
        values.append(auroc(s[np.r_[picked[0], picked[1]]], labels))
    return float(np.percentile(values, 5)), float(np.percentile(values, 95))


def known_vs_unknown(
    in_catalog: Sequence[float], known: Sequence[bool], items: Sequence[str]
) -> dict[str, Any]:
    """``auroc_known_vs_unknown`` of ``in_catalog`` and its ``auroc_interval_90`` over the queries' true
    ``items``; None each without both known and unknown queries."""
    is_known = np.asarray(known, bool)
    if is_known.all() or not is_known.any():
        return {"auroc_known_vs_unknown": None, "auroc_interval_90": None}
    return {
        "auroc_known_vs_unknown": auroc(in_catalog, is_known),
        "auroc_interval_90": list(auroc_interval(in_catalog, is_known, items)),
    }


def precision_lower_bound(hits: int, answers: int, z: float = ONE_SIDED_5_PERCENT) -> float | None:
    """The one-sided lower confidence bound (Wilson score, ``z`` standard deviations) of a precision of
    ``hits`` right among ``answers``: 13 of 13 right bounds it only at 0.83. None without answers."""
    if not 0 <= hits <= answers:
        raise ValueError(f"need 0 <= hits <= answers, got {hits} and {answers}")
    if not answers:
        return None
    share, z2 = hits / answers, z * z
    centre = share + z2 / (2 * answers)
    spread = z * math.sqrt(share * (1 - share) / answers + z2 / (4 * answers * answers))
    return float((centre - spread) / (1 + z2 / answers))


def answers_to_show(precision: float, z: float = ONE_SIDED_5_PERCENT) -> int | None:
    """How many IDENTIFIED answers, all right, it takes for ``precision_lower_bound`` to reach
    ``precision`` (0.99: 268); None for a precision of 1, which no sample can show."""
    if not 0.0 < precision <= 1.0:
        raise ValueError(f"need a precision in (0, 1], got {precision}")
    return None if precision == 1.0 else math.ceil(precision * z * z / (1.0 - precision))


def risk_coverage(confidence: Sequence[float], correct: Sequence[bool]) -> list[tuple[float, float]]:
    """(coverage, risk) when only the answers at or above each confidence are kept, most confident
    first: risk = their share of wrong top items. At most CURVE_POINTS points, the last at coverage 1."""
    p, y = np.asarray(confidence, np.float64), np.asarray(correct, bool)
    order = np.argsort(-p, kind="stable")
    wrong = np.cumsum(~y[order])
    last = np.r_[np.nonzero(np.diff(p[order]))[0], len(p) - 1]  # the last answer of each distinct p
    keep = last[np.unique(np.linspace(0, len(last) - 1, min(CURVE_POINTS, len(last))).round().astype(int))]
    return [(float((k + 1) / len(p)), float(wrong[k] / (k + 1))) for k in keep]


def open_set_figures(
    verdicts: Sequence[Verdict],
    ambiguities: Sequence[Ambiguity],
    confidence: Sequence[float],
    in_catalog: Sequence[float],
    correct: Sequence[bool],
    known: Sequence[bool],
    items: Sequence[str],
) -> dict[str, Any]:
    """The figures of calibrated answers: ECE of ``confidence`` (P(top item right)) against ``correct``,
    beside ``calibrated_ece``; AUROC of ``in_catalog`` separating ``known`` queries from those of items
    the catalog lacks, with its ``auroc_interval`` over the queries' true ``items``; precision (and
    its ``precision_lower_bound``) and coverage of IDENTIFIED (coverage: share of all queries); how
    often unknown items come back NOT_IN_CATALOG; the verdicts, and the AMBIGUOUS ones by why
    (``ambiguities``); the risk-coverage curve."""
    verdict = np.array([v.value for v in verdicts])
    y, is_known = np.asarray(correct, bool), np.asarray(known, bool)
    identified = verdict == Verdict.IDENTIFIED.value
    identified_right = int(y[identified].sum())
    return {
        "queries": len(verdict),
        "unknown_queries": int((~is_known).sum()),
        "ece": expected_calibration_error(confidence, y),
        "ece_if_calibrated": calibrated_ece(confidence),
        **known_vs_unknown(in_catalog, is_known, items),
        "identified_precision": float(y[identified].mean()) if identified.any() else None,
        "identified_precision_lower_95": precision_lower_bound(identified_right, int(identified.sum())),
        "identified_coverage": float(identified.mean()),
        "identified_coverage_of_known": float(identified[is_known].mean()) if is_known.any() else None,
        "unknown_not_in_catalog_rate": (
            float((verdict[~is_known] == Verdict.NOT_IN_CATALOG.value).mean()) if (~is_known).any() else None
        ),
        "verdicts": {v.value: int((verdict == v.value).sum()) for v in Verdict},
        "ambiguous_by_why": {
            why.value: sum(a is why for a in ambiguities)
            for why in Ambiguity
            if why is not Ambiguity.UNSPECIFIED
        },
        "risk_coverage": risk_coverage(confidence, y),
    }


def format_figure(value: object) -> str:
    """A figure as reports print it: floats to 3 decimals, an interval as "low-high", counts by name
    as "identified 16, ambiguous 3", None as "-"."""
    if isinstance(value, list | tuple):
        return "-".join(format_figure(v) for v in value)
    if isinstance(value, Mapping):
        return ", ".join(f"{name} {format_figure(count)}" for name, count in value.items())
    return "-" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)


def open_set_markdown(figures: dict[str, Any]) -> str:
    """``open_set_figures`` as the Markdown lines ``roboeye eval`` prints."""

    keys = [
        "queries", "unknown_queries", "ece", "ece_if_calibrated", "auroc_known_vs_unknown",
        "auroc_interval_90", "identified_precision", "identified_precision_lower_95", "identified_coverage",
        "identified_coverage_of_known", "unknown_not_in_catalog_rate",
    ]  # fmt: skip
    return "\n".join(
        ["| open set | |", "| --- | ---: |"]
        + [f"| {key} | {format_figure(figures[key])} |" for key in keys]
        + [f"| verdicts | {format_figure(figures['verdicts'])} |"]
        + [f"| ambiguous by why | {format_figure(figures['ambiguous_by_why'])} |", ""]
    )


# ---------------------------------------------------------------- container galleries


def read_containers_csv(path: Path) -> dict[str, list[str]]:
    """``container_id,item_id`` rows -> container id -> item ids (in file order, no duplicates)."""
    containers: dict[str, list[str]] = {}
    for row in read_csv_rows(path, ("container_id", "item_id")):
        items = containers.setdefault(row["container_id"].strip(), [])
        if row["item_id"].strip() not in items:
            items.append(row["item_id"].strip())
    return containers


def container_galleries(queries: Sequence[LabelledQuery], containers: Mapping[str, list[str]]) -> Galleries:
    """Each query's gallery = the items of its ``container_id``; the container must hold the true item."""
    galleries = {}
    for q in queries:
        if not q.container_id:
            raise ValueError(f"query {q.query_id} has no container_id; the queries CSV needs that column")
        if q.container_id not in containers:
            raise ValueError(f"query {q.query_id}: container {q.container_id!r} is not in the containers CSV")
        if q.item_id not in containers[q.container_id]:
            raise ValueError(
                f"query {q.query_id}: container {q.container_id!r} does not hold its item {q.item_id!r}"
            )
        galleries[q.query_id] = list(containers[q.container_id])
    return galleries


def random_galleries(
    queries: Sequence[LabelledQuery], items: Sequence[str], size: int, seed: int
) -> Galleries:
    """A random container of ``size`` catalog items per query, always holding the true item (seeded)."""
    catalog = sorted(set(items))
    if not 1 <= size <= len(catalog):
        raise ValueError(f"container size must be in [1, {len(catalog)}] (the catalog's items), got {size}")
    rng = random.Random(seed)
    galleries = {}
    for q in queries:
        if q.item_id not in catalog:
            raise ValueError(f"query {q.query_id}: item {q.item_id!r} is not in the catalog")
        others = rng.sample([i for i in catalog if i != q.item_id], size - 1)
        galleries[q.query_id] = sorted([q.item_id, *others])
    return galleries


# ---------------------------------------------------------------- the policy loop


@dataclass
class QueryOutcome:
    query: LabelledQuery
    answer: Identification
    seconds: float  # wall time seen by the caller (all its calls, with views on demand)
    views_used: int = 1  # the views the last call sent

    @property
    def ranked_items(self) -> list[str]:
        return [m.item_id for m in self.answer.matches]


def request_for(
    query: LabelledQuery,
    policy: RerankPolicy,
    top_k: int = EVAL_TOP_K,
    candidates: Sequence[str] = (),
    min_confidence: float | None = None,
    views: int | None = None,
    shift: Shift | None = None,
) -> IdentifyRequest:
    """The request for ``query``'s first ``views`` views (None: all), under ``shift`` (name, seed)
    if given (``indexer.shifts``)."""
    encoded = [p.read_bytes() for p in query.images[:views]]
    if shift is not None:
        name, seed = shift
        encoded = [shift_view(data, name, seed, f"{query.query_id}/{n}") for n, data in enumerate(encoded)]
    return IdentifyRequest(
        views=encoded,
        candidate_item_ids=list(candidates),
        top_k=top_k,
        policy=policy,
        min_confidence=min_confidence,
    )


def run_queries(
    identify: IdentifyFn,
    queries: Sequence[LabelledQuery],
    policy: RerankPolicy,
    top_k: int = EVAL_TOP_K,
    galleries: Galleries | None = None,
    min_confidence: float | None = None,
    views_on_demand: bool = False,
    max_views: int | None = None,
    shift: Shift | None = None,
) -> list[QueryOutcome]:
    """Each query's answer on its first ``max_views`` views (None: all), under ``shift``.
    ``views_on_demand``: its first view, and the next one again and again (with those before)
    while the answer says another view may settle it, as a robot would."""
    if max_views is not None and max_views < 1:
        raise ValueError(f"max_views must be at least 1, got {max_views}")
    outcomes = []
    for query in queries:
        candidates = (galleries or {}).get(query.query_id, ())
        available = len(query.images) if max_views is None else min(max_views, len(query.images))
        views = 1 if views_on_demand else available
        start = time.perf_counter()
        while True:
            request = request_for(query, policy, top_k, candidates, min_confidence, views, shift)
            answer = _ask(identify, query, request)
            if not (views_on_demand and answer.another_view_may_settle and views < available):
                break
            views += 1
        outcomes.append(QueryOutcome(query, answer, time.perf_counter() - start, views))
    return outcomes


def _ask(identify: IdentifyFn, query: LabelledQuery, request: IdentifyRequest) -> Identification:
    try:
        return identify(request)
    except InvalidInputError as exc:  # it says "view N ...": name the query and its files too
        files = ", ".join(p.name for p in query.images[: len(request.views)])
        raise InvalidInputError(f"query {query.query_id} ({files}): {exc}") from None


def recall_at(outcomes: Sequence[QueryOutcome], k: int) -> float:
    return recall_at_k([o.ranked_items for o in outcomes], [o.query.item_id for o in outcomes], k)


ANSWER_COLUMNS = (
    "query_id", "true_item", "known", "verdict", "confidence", "in_catalog_confidence", "right",
    "item_1", "score_1", "words_1", "item_2", "score_2", "words_2", "item_3", "score_3", "words_3",
    "fired", "degraded", "views", "words_read", "ambiguity",
)  # fmt: skip


def answer_rows(
    outcomes: Sequence[QueryOutcome], catalog_items: Collection[str] | None = None
) -> list[list[object]]:
    """One row per query (``ANSWER_COLUMNS``) for ``roboeye eval --answers``: what came back and
    whether it was right, with each of the top 3 items' words read for it and against it
    (``describe_words``), whether the words were read at all (stage two reads them wherever
    ``IdentifyCatalog.words_needed``, fired or not: the read's cost), and why an answer is
    AMBIGUOUS. ``known`` is blank where the catalog's items are not known (a server run), as are the
    confidences an answer does not carry."""

    def figure(value: float | None) -> str:
        return "" if value is None else f"{value:.4f}"

    rows = []
    for o in outcomes:
        top = [
            [m.item_id, figure(m.score), describe_words(m.matched_words, m.contradicting_words)]
            for m in o.answer.matches[:3]
        ]
        top += [["", "", ""]] * (3 - len(top))
        known = "" if catalog_items is None else int(o.query.item_id in catalog_items)
        rows.append([
            o.query.query_id, o.query.item_id, known, o.answer.verdict.name,
            figure(o.answer.confidence), figure(o.answer.in_catalog_confidence),
            int(o.ranked_items[:1] == [o.query.item_id]), *(v for match in top for v in match),
            int(o.answer.reranked), int(o.answer.degraded), o.views_used,
            int(any(m.text_score is not None for m in o.answer.matches)),
            "" if o.answer.ambiguity is Ambiguity.UNSPECIFIED else o.answer.ambiguity.value,
        ])  # fmt: skip
    return rows


def summarise(
    all_outcomes: Sequence[QueryOutcome], catalog_items: Collection[str] | None = None
) -> dict[str, Any]:
    """The figures ``roboeye eval --json`` prints.

    Ranking figures are over the queries whose item is in ``catalog_items`` (None: all); the
    ``open_set`` figures, when the answers carry a confidence, are over all queries. The stage-one
    ceiling (the true item among the items of the K references re-ranking sees) needs the full 2D
    ranking, so it is there only for in-process runs.
    """
    if not all_outcomes:
        raise ValueError("no queries were evaluated")
    known = [catalog_items is None or o.query.item_id in catalog_items for o in all_outcomes]
    outcomes = [o for o, k in zip(all_outcomes, known, strict=True) if k]
    if not outcomes:
        raise ValueError("none of the queries' items is in the catalog")
    truths = [o.query.item_id for o in outcomes]
    seconds = np.array([o.seconds for o in outcomes])
    stage = {
        name: float(np.mean([getattr(o.answer.timings, name) for o in outcomes]))
        for name in ("decode_seconds", "embed_seconds", "search_seconds", "gate_seconds", "rerank_seconds")
    }
    fired = [o.answer.reranked or o.answer.degraded for o in outcomes]
    summary: dict[str, Any] = {
        "queries": len(outcomes),
        "recall@1": recall_at(outcomes, 1),
        "recall@2": recall_at(outcomes, 2),
        "recall@3": recall_at(outcomes, 3),
        "mrr": mean_reciprocal_rank([o.ranked_items for o in outcomes], truths),
    }
    if all(o.answer.pool_items for o in outcomes):
        summary["ceiling_recall@K"] = float(
            np.mean([o.query.item_id in o.answer.ranking_2d[: o.answer.pool_items] for o in outcomes])
        )
    summary.update(
        {
            "mean_views_used": float(np.mean([o.views_used for o in outcomes])),
            "fire_rate": float(np.mean(fired)),
            "degraded_rate": float(np.mean([o.answer.degraded for o in outcomes])),
            "seconds_per_query": float(seconds.mean()),
            "p95_seconds": float(np.percentile(seconds, 95)),
            **{"mean_" + name: value for name, value in stage.items()},
        }
    )
    if all(o.answer.confidence is not None for o in all_outcomes):
        answers = [o.answer for o in all_outcomes]
        summary["open_set"] = open_set_figures(
            [a.verdict for a in answers],
            [a.ambiguity for a in answers],
            [a.confidence for a in answers],
            [a.confidence if a.in_catalog_confidence is None else a.in_catalog_confidence for a in answers],
            [o.ranked_items[:1] == [o.query.item_id] for o in all_outcomes],
            known,
            [o.query.item_id for o in all_outcomes],
        )
    return summary


def local_engine(bundle: Path, settings: IdentifySettings | None = None) -> IdentifyEngine:
    """Both stages in this process, on the same domain code the services run."""
    return IdentifyEngine(
        IdentifyCatalog.load(bundle), LocalReranker(RerankEngine(RerankCatalog.load(bundle))), settings
    )
