"""``roboeye gate train``: label training queries (M3AT MRR rule or the top-3 score rule), train, publish."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from indexer.csv_files import LabelledQuery
from indexer.evaluate import Galleries, IdentifyFn, run_queries
from roboeye.bundle import Manifest, publish, publish_root_of, read_manifest, staged_version, write_manifest
from roboeye.gate import GATE_FILE, LABEL_RULES, GateTrainingConfig, TrainedGate, gate_input, train_gate
from roboeye.identify import RerankPolicy


def label_queries(
    identify: IdentifyFn,
    queries: Sequence[LabelledQuery],
    rule: str = "mrr",
    galleries: Galleries | None = None,
    input_kind: str = "embedding",
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Re-rank every query once (ALWAYS) and label it.

    Returns features (B, D') = the gate's ``input_kind`` input per query; labels (B,) = 1 where
    re-ranking helps by ``rule`` ("mrr" or "topk"); and (hit@1 2D, hit@1
    re-ranked), each (B,) 0/1, for choosing the threshold.
    """
    if rule not in LABEL_RULES:
        raise ValueError(f"unknown label rule {rule!r}; known: {sorted(LABEL_RULES)}")
    outcomes = run_queries(identify, queries, RerankPolicy.ALWAYS, galleries=galleries)
    features = np.stack([gate_input(input_kind, o.answer.embedding, o.answer.scores_2d) for o in outcomes])
    labels = np.array(
        [LABEL_RULES[rule](o.answer.ranking_2d, o.ranked_items, o.query.item_id) for o in outcomes],
        dtype=np.int64,
    )
    hit_2d = np.array([o.answer.ranking_2d[:1] == [o.query.item_id] for o in outcomes], np.int64)
    hit_reranked = np.array([o.ranked_items[:1] == [o.query.item_id] for o in outcomes], np.int64)
    return features, labels, (hit_2d, hit_reranked)


def _link_or_copy(source: Path, target: Path) -> None:
    """Published files are immutable, so a new version may share them by hard link."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def publish_with_gate(bundle: Manifest, gate: TrainedGate, training: dict) -> Manifest:
    """A new version = the old bundle's files plus ``gate.pt``; the old version stays untouched."""
    root = publish_root_of(bundle.directory)
    content = {
        k: v for k, v in bundle.data.items() if k not in ("format_version", "version", "created_at", "files")
    }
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
    identify: IdentifyFn,
    config: GateTrainingConfig,
    progress: Callable[[str], None] = print,
    galleries: Galleries | None = None,
) -> Manifest:
    bundle = read_manifest(bundle_path)
    features, labels, hits = label_queries(identify, queries, config.label_rule, galleries, config.input_kind)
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
    manifest = publish_with_gate(bundle, gate, {"queries": len(labels), "config": vars(config)})
    progress(f"published {manifest.directory}")
    return manifest
