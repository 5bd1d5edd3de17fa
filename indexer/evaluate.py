"""``roboeye eval``: Recall@k, MRR, gate fire rate and latency of a policy over labelled queries.

The same loop runs in process (``IdentifyEngine.identify``) or through a live
Identifier service: only the ``identify`` callable differs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from indexer.csv_files import LabelledQuery
from roboeye.gate import reciprocal_rank
from roboeye.identify import (
    Identification,
    IdentifyCatalog,
    IdentifyEngine,
    IdentifyRequest,
    IdentifySettings,
    RerankPolicy,
)
from roboeye.rerank import LocalReranker, RerankCatalog, RerankEngine

IdentifyFn = Callable[[IdentifyRequest], Identification]
EVAL_TOP_K = 100  # MRR is computed over this many ranked items


@dataclass
class QueryOutcome:
    query: LabelledQuery
    answer: Identification
    seconds: float  # wall time seen by the caller

    @property
    def ranked_items(self) -> list[str]:
        return [m.item_id for m in self.answer.matches]


def request_for(query: LabelledQuery, policy: RerankPolicy, top_k: int = EVAL_TOP_K) -> IdentifyRequest:
    return IdentifyRequest(views=[p.read_bytes() for p in query.images], top_k=top_k, policy=policy)


def run_queries(
    identify: IdentifyFn, queries: Sequence[LabelledQuery], policy: RerankPolicy, top_k: int = EVAL_TOP_K
) -> list[QueryOutcome]:
    outcomes = []
    for query in queries:
        request = request_for(query, policy, top_k)
        start = time.perf_counter()
        answer = identify(request)
        outcomes.append(QueryOutcome(query, answer, time.perf_counter() - start))
    return outcomes


def recall_at(outcomes: Sequence[QueryOutcome], k: int) -> float:
    return float(np.mean([o.query.item_id in o.ranked_items[:k] for o in outcomes]))


def summarise(outcomes: Sequence[QueryOutcome]) -> dict[str, float | int]:
    """The figures ``roboeye eval --json`` prints."""
    if not outcomes:
        raise ValueError("no queries were evaluated")
    seconds = np.array([o.seconds for o in outcomes])
    stage = {
        name: float(np.mean([getattr(o.answer.timings, name) for o in outcomes]))
        for name in ("decode_seconds", "embed_seconds", "search_seconds", "gate_seconds", "rerank_seconds")
    }
    fired = [o.answer.reranked or o.answer.degraded for o in outcomes]
    return {
        "queries": len(outcomes),
        "recall@1": recall_at(outcomes, 1),
        "recall@2": recall_at(outcomes, 2),
        "recall@3": recall_at(outcomes, 3),
        "mrr": float(np.mean([reciprocal_rank(o.ranked_items, o.query.item_id) for o in outcomes])),
        "fire_rate": float(np.mean(fired)),
        "degraded_rate": float(np.mean([o.answer.degraded for o in outcomes])),
        "seconds_per_query": float(seconds.mean()),
        "p95_seconds": float(np.percentile(seconds, 95)),
        **{"mean_" + name: value for name, value in stage.items()},
    }


def local_engine(bundle: Path, settings: IdentifySettings | None = None) -> IdentifyEngine:
    """Both stages in this process, on the same domain code the services run."""
    return IdentifyEngine(
        IdentifyCatalog.load(bundle), LocalReranker(RerankEngine(RerankCatalog.load(bundle))), settings
    )
