"""``roboeye gate train``: label training queries by the M3AT rule, train the gate, publish a new version."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from indexer.csv_files import LabelledQuery
from indexer.evaluate import IdentifyFn, run_queries
from roboeye.bundle import Manifest, publish, publish_root_of, read_manifest, staged_version, write_manifest
from roboeye.gate import GATE_FILE, GateTrainingConfig, TrainedGate, mrr_label, train_gate
from roboeye.identify import RerankPolicy


def label_queries(identify: IdentifyFn, queries: Sequence[LabelledQuery]) -> tuple[np.ndarray, np.ndarray]:
    """Features (B, D) = fused query embeddings; labels (B,) = 1 where re-ranking raises the MRR."""
    outcomes = run_queries(identify, queries, RerankPolicy.ALWAYS)
    features = np.stack([o.answer.embedding for o in outcomes])
    labels = np.array(
        [mrr_label(o.answer.ranking_2d, o.ranked_items, o.query.item_id) for o in outcomes], dtype=np.int64
    )
    return features, labels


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
) -> Manifest:
    bundle = read_manifest(bundle_path)
    features, labels = label_queries(identify, queries)
    progress(f"labelled {len(labels)} queries: {int(labels.sum())} gain from re-ranking")
    gate = train_gate(features, labels, config)
    progress(
        f"trained the gate: loss {gate.stats['loss_first']:.3f} -> {gate.stats['loss_last']:.3f}, "
        f"fires on {gate.stats['train_fire_rate']:.0%} of training queries"
    )
    manifest = publish_with_gate(bundle, gate, {"queries": len(labels), "config": vars(config)})
    progress(f"published {manifest.directory}")
    return manifest
