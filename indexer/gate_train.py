"""``roboeye gate train``: choose K and w, label the training queries, train the gate, publish.

One pass of evidence per training query (2D ranking and the geometric score of
the 2D top max(K) references, as the ablation collects it) serves three uses:
1. the re-ranking settings, pool size K and fusion weight w, are chosen by the
   ALWAYS policy's Recall@1 over a small grid (ties: higher MRR, then smaller K);
2. each query is labelled by the M3AT MRR rule (or the published top-3 rule)
   with those settings;
3. the gate is trained on the labels, and its threshold chosen on a held-out part.
The new version's manifest carries the chosen K and w and the whole grid.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from indexer.ablation import QueryEvidence, collect_evidence, ranking
from indexer.csv_files import LabelledQuery, seeded_sample
from indexer.evaluate import Galleries, mean_reciprocal_rank, recall_at_k
from roboeye.bundle import Manifest, publish, publish_root_of, staged_version, write_manifest
from roboeye.gate import GATE_FILE, LABEL_RULES, GateTrainingConfig, TrainedGate, gate_input, train_gate
from roboeye.identify import IdentifyCatalog, rank_items
from roboeye.rerank import RerankCatalog


@dataclass(frozen=True)
class RerankChoice:
    pool_size: int
    fusion_weight: float
    recall_at_1: float
    mrr: float


def choose_rerank_settings(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    pool_sizes: Sequence[int],
    fusion_weights: Sequence[float],
) -> tuple[RerankChoice, list[RerankChoice]]:
    """The (K, w) whose ALWAYS ranking has the best Recall@1, then MRR, then the smallest K; and the grid."""
    if not evidence or not pool_sizes or not fusion_weights:
        raise ValueError("need queries, pool sizes and fusion weights to choose the re-ranking settings")
    truths = [e.truth for e in evidence]
    grid = []
    for k in sorted(set(pool_sizes)):
        for w in sorted(set(fusion_weights)):
            ranked = [ranking(e, item_of_reference, k, w) for e in evidence]
            recall, mrr = recall_at_k(ranked, truths, 1), mean_reciprocal_rank(ranked, truths)
            grid.append(RerankChoice(k, w, recall, mrr))
    best = max(grid, key=lambda c: (round(c.recall_at_1, 9), round(c.mrr, 9), -c.pool_size))
    return best, grid


def label_evidence(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    choice: RerankChoice,
    rule: str = "mrr",
    input_kind: str = "embedding",
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Gate features, labels and hits for queries re-ranked with ``choice``.

    Returns features (B, D') = the gate's ``input_kind`` input per query; labels (B,) = 1 where
    re-ranking helps by ``rule`` ("mrr" or "topk"); and (hit@1 2D, hit@1 re-ranked), each (B,)
    0/1, for choosing the threshold.
    """
    if rule not in LABEL_RULES:
        raise ValueError(f"unknown label rule {rule!r}; known: {sorted(LABEL_RULES)}")
    features, labels, hit_2d, hit_reranked = [], [], [], []
    for ev in evidence:
        before = ranking(ev, item_of_reference)
        after = ranking(ev, item_of_reference, choice.pool_size, choice.fusion_weight)
        item_scores = [score for _, _, score in rank_items(ev.ref_scores, ev.ref_ids, item_of_reference)]
        features.append(gate_input(input_kind, ev.embedding, item_scores))
        labels.append(LABEL_RULES[rule](before, after, ev.truth))
        hit_2d.append(before[:1] == [ev.truth])
        hit_reranked.append(after[:1] == [ev.truth])
    hits = (np.array(hit_2d, np.int64), np.array(hit_reranked, np.int64))
    return np.stack(features), np.array(labels, np.int64), hits


def unseen_queries(bundle: Manifest, queries: Sequence[LabelledQuery]) -> list[LabelledQuery]:
    """The queries the bundle's embedder was not fitted on: labels from fitted ones would flatter 2D."""
    fitted = set(bundle.data["embedder"].get("fitted_on_queries", ()))
    unseen = [q for q in queries if q.query_id not in fitted]
    if not unseen:
        raise ValueError(
            f"all {len(queries)} training queries were used to fit the embedder; "
            "train the gate on others (index build --max-train-queries keeps some back)"
        )
    return unseen


def _link_or_copy(source: Path, target: Path) -> None:
    """Published files are immutable, so a new version may share them by hard link."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def publish_with_gate(
    bundle: Manifest, gate: TrainedGate, training: dict, rerank: RerankChoice | None = None
) -> Manifest:
    """A new version = the old bundle's files plus ``gate.pt`` (and the chosen K and w); the old stays."""
    root = publish_root_of(bundle.directory)
    content = {
        k: v for k, v in bundle.data.items() if k not in ("format_version", "version", "created_at", "files")
    }
    if rerank is not None:
        content["rerank"] = {"pool_size": rerank.pool_size, "fusion_weight": rerank.fusion_weight}
    content["gate"] = {
        "threshold": gate.threshold,
        "stats": gate.stats,
        "training": training,
        "parent": bundle.version,
    }
    with staged_version(root) as (staging, version):
        for name in bundle.data["files"]:
            if name != GATE_FILE:
                _link_or_copy(bundle.directory / name, staging / name)
        (staging / GATE_FILE).write_bytes(gate.to_bytes())
        data = write_manifest(staging, version, content)
    publish(root, version)
    return Manifest(root / version, data)


def train_and_publish(
    bundle_path: Path,
    queries: Sequence[LabelledQuery],
    config: GateTrainingConfig,
    progress: Callable[[str], None] = print,
    galleries: Galleries | None = None,
    max_queries: int | None = None,
) -> Manifest:
    """Train on the queries the embedder was not fitted on (a ``config.seed`` sample of ``max_queries``)."""
    catalog = IdentifyCatalog.load(bundle_path)
    bundle = catalog.manifest
    rerank = RerankCatalog.load(bundle.directory)
    unseen = unseen_queries(bundle, queries)
    if len(unseen) < len(queries):
        progress(f"left out {len(queries) - len(unseen)} queries the embedder was fitted on")
    queries = seeded_sample(unseen, max_queries, config.seed)
    evidence = collect_evidence(
        catalog, rerank, queries, max(config.pool_sizes), galleries, geo_all_max=0, progress=progress
    )
    item_of_reference = catalog.index.item_of_reference
    choice, grid = choose_rerank_settings(
        evidence, item_of_reference, config.pool_sizes, config.fusion_weights
    )
    progress(
        f"re-ranking settings: K={choice.pool_size}, w={choice.fusion_weight:g} "
        f"(ALWAYS Recall@1 {choice.recall_at_1:.3f} on the training queries; "
        f"the grid ranged {min(c.recall_at_1 for c in grid):.3f}-{choice.recall_at_1:.3f})"
    )
    features, labels, hits = label_evidence(
        evidence, item_of_reference, choice, config.label_rule, config.input_kind
    )
    progress(
        f"labelled {len(labels)} queries ({config.label_rule} rule): "
        f"{int(labels.sum())} gain from re-ranking; "
        f"Recall@1 2D {hits[0].mean():.3f}, re-ranked {hits[1].mean():.3f}"
    )
    gate = train_gate(features, labels, config, hits)
    progress(
        f"trained the gate: {gate.stats['epochs_run']} epochs (best {gate.stats['best_epoch']}), "
        f"loss {gate.stats['loss_first']:.3f} -> {gate.stats['loss_last']:.3f}; threshold "
        f"{gate.threshold:.3f} {gate.stats['threshold_selection']}"
    )
    training = {"queries": len(labels), "config": asdict(config), "rerank_grid": [asdict(c) for c in grid]}
    manifest = publish_with_gate(bundle, gate, training, choice)
    progress(f"published {manifest.directory}")
    return manifest
