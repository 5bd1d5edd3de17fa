"""``roboeye eval``: Recall@k, MRR, stage-one ceiling, gate fire rate and latency of a policy.

The same loop runs in process (``IdentifyEngine.identify``) or through a live
Identifier service: only the ``identify`` callable differs. Galleries are
global, or per-query containers (a CSV of ``container_id,item_id`` rows, or
random containers of N items that always hold the true item).
"""

from __future__ import annotations

import csv
import random
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from indexer.csv_files import LabelledQuery
from roboeye.gate import reciprocal_rank
from roboeye.identification import Identification, IdentifyRequest, RerankPolicy
from roboeye.identify import IdentifyCatalog, IdentifyEngine, IdentifySettings
from roboeye.rerank import LocalReranker, RerankCatalog, RerankEngine

IdentifyFn = Callable[[IdentifyRequest], Identification]
EVAL_TOP_K = 100  # MRR is computed over this many ranked items
Galleries = Mapping[str, list[str]]  # query_id -> candidate item ids (absent = global gallery)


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


def precision_recall(predicted: Sequence[bool], actual: Sequence[bool]) -> tuple[float, float]:
    """Precision and recall of boolean predictions (0 where undefined)."""
    p, a = np.asarray(predicted, bool), np.asarray(actual, bool)
    hits = float((p & a).sum())
    return hits / max(float(p.sum()), 1.0), hits / max(float(a.sum()), 1.0)


# ---------------------------------------------------------------- container galleries


def read_containers_csv(path: Path) -> dict[str, list[str]]:
    """``container_id,item_id`` rows -> container id -> item ids (in file order, no duplicates)."""
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in ("container_id", "item_id") if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: header lacks column(s) {missing}; expected container_id,item_id")
            rows = list(reader)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    containers: dict[str, list[str]] = {}
    for row in rows:
        items = containers.setdefault(row["container_id"].strip(), [])
        if row["item_id"].strip() not in items:
            items.append(row["item_id"].strip())
    if not containers:
        raise ValueError(f"{path} has a header but no rows")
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
    seconds: float  # wall time seen by the caller

    @property
    def ranked_items(self) -> list[str]:
        return [m.item_id for m in self.answer.matches]


def request_for(
    query: LabelledQuery, policy: RerankPolicy, top_k: int = EVAL_TOP_K, candidates: Sequence[str] = ()
) -> IdentifyRequest:
    return IdentifyRequest(
        views=[p.read_bytes() for p in query.images],
        candidate_item_ids=list(candidates),
        top_k=top_k,
        policy=policy,
    )


def run_queries(
    identify: IdentifyFn,
    queries: Sequence[LabelledQuery],
    policy: RerankPolicy,
    top_k: int = EVAL_TOP_K,
    galleries: Galleries | None = None,
) -> list[QueryOutcome]:
    outcomes = []
    for query in queries:
        request = request_for(query, policy, top_k, (galleries or {}).get(query.query_id, ()))
        start = time.perf_counter()
        answer = identify(request)
        outcomes.append(QueryOutcome(query, answer, time.perf_counter() - start))
    return outcomes


def recall_at(outcomes: Sequence[QueryOutcome], k: int) -> float:
    return recall_at_k([o.ranked_items for o in outcomes], [o.query.item_id for o in outcomes], k)


def summarise(outcomes: Sequence[QueryOutcome]) -> dict[str, float | int]:
    """The figures ``roboeye eval --json`` prints.

    The stage-one ceiling (the true item among the items of the K references re-ranking
    sees) needs the full 2D ranking, so it is there only for in-process runs.
    """
    if not outcomes:
        raise ValueError("no queries were evaluated")
    truths = [o.query.item_id for o in outcomes]
    seconds = np.array([o.seconds for o in outcomes])
    stage = {
        name: float(np.mean([getattr(o.answer.timings, name) for o in outcomes]))
        for name in ("decode_seconds", "embed_seconds", "search_seconds", "gate_seconds", "rerank_seconds")
    }
    fired = [o.answer.reranked or o.answer.degraded for o in outcomes]
    summary: dict[str, float | int] = {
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
            "fire_rate": float(np.mean(fired)),
            "degraded_rate": float(np.mean([o.answer.degraded for o in outcomes])),
            "seconds_per_query": float(seconds.mean()),
            "p95_seconds": float(np.percentile(seconds, 95)),
            **{"mean_" + name: value for name, value in stage.items()},
        }
    )
    return summary


def local_engine(bundle: Path, settings: IdentifySettings | None = None) -> IdentifyEngine:
    """Both stages in this process, on the same domain code the services run."""
    return IdentifyEngine(
        IdentifyCatalog.load(bundle), LocalReranker(RerankEngine(RerankCatalog.load(bundle))), settings
    )
