"""The re-ranking gate of the RoboEye paper ("3D-feature-awareness" module) and its training.

From the query's 2D embedding it predicts whether geometric re-ranking of the
2D top K will improve the answer. Labels follow the M3AT rule: positive when
the MRR after re-ranking beats the 2D MRR. Legend: B queries, D embedding dim.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from roboeye.errors import BundleError

GATE_FILE = "gate.pt"


class Gate(nn.Module):
    """LayerNorm(D) -> Linear(D, 64) -> GELU -> Linear(64, 2); class 1 = "re-rank"."""

    def __init__(self, dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.classifier = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 2))
        for module in self.classifier:
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, D) float32 -> logits (B, 2)."""
        return self.classifier(self.norm(x))


def reciprocal_rank(ranked_items: list[str], true_item: str) -> float:
    """1/rank of ``true_item`` in ``ranked_items`` (1-based), 0 when absent."""
    try:
        return 1.0 / (ranked_items.index(true_item) + 1)
    except ValueError:
        return 0.0


def mrr_label(ranked_2d: list[str], ranked_reranked: list[str], true_item: str) -> int:
    """M3AT rule: 1 when re-ranking raises the reciprocal rank of the true item, else 0."""
    return int(reciprocal_rank(ranked_reranked, true_item) > reciprocal_rank(ranked_2d, true_item))


@dataclass
class GateTrainingConfig:
    positive_weight: float = 4.0  # class weights [1, positive_weight]
    hidden: int = 64
    epochs: int = 30
    batch_size: int = 32
    learning_rate: float = 1e-3
    weight_decay: float = 0.05
    seed: int = 0


@dataclass
class TrainedGate:
    model: Gate
    threshold: float  # fire when P(re-rank) >= threshold
    stats: dict[str, Any]

    def probability(self, embedding: np.ndarray) -> float:
        with torch.inference_mode():
            logits = self.model(torch.from_numpy(np.ascontiguousarray(embedding, np.float32)).reshape(1, -1))
            return float(torch.softmax(logits, dim=-1)[0, 1])

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        torch.save(
            {
                "state_dict": self.model.state_dict(),
                "dim": self.model.norm.normalized_shape[0],
                "hidden": self.model.classifier[0].out_features,
                "threshold": self.threshold,
                "stats": self.stats,
            },
            buffer,
        )
        return buffer.getvalue()

    @classmethod
    def load(cls, path: Path, expected_dim: int) -> TrainedGate:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            model = Gate(int(blob["dim"]), int(blob["hidden"]))
            model.load_state_dict(blob["state_dict"])
        except (OSError, RuntimeError, KeyError) as exc:
            raise BundleError(f"cannot load the gate from {path}: {exc}") from None
        if int(blob["dim"]) != expected_dim:
            raise BundleError(
                f"the gate in {path} takes {blob['dim']}-d input, the catalog embeds {expected_dim}-d"
            )
        model.eval()
        return cls(model, float(blob["threshold"]), dict(blob["stats"]))


@contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    """Tiny models train many times faster on one thread than with OpenMP workers waiting on a busy core."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@_torch_threads(1)
def train_gate(features: np.ndarray, labels: np.ndarray, config: GateTrainingConfig) -> TrainedGate:
    """AdamW on (B, D) features and (B,) 0/1 labels: class-weighted cross-entropy, shuffled mini-batches."""
    if len(features) != len(labels) or len(features) == 0:
        raise ValueError(
            f"need matching non-empty features and labels, got {len(features)} and {len(labels)}"
        )
    torch.manual_seed(config.seed)
    x = torch.from_numpy(np.ascontiguousarray(features, np.float32))
    y = torch.from_numpy(np.asarray(labels, np.int64))
    model = Gate(x.shape[1], config.hidden)
    loss_fn = nn.CrossEntropyLoss(weight=torch.tensor([1.0, config.positive_weight]))
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    generator = torch.Generator().manual_seed(config.seed)
    losses = []
    for _ in range(config.epochs):
        epoch_loss = 0.0
        for batch in torch.randperm(len(x), generator=generator).split(config.batch_size):
            optimiser.zero_grad()
            loss = loss_fn(model(x[batch]), y[batch])
            loss.backward()
            optimiser.step()
            epoch_loss += loss.item() * len(batch)
        losses.append(epoch_loss / len(x))
    model.eval()
    with torch.inference_mode():
        fire = torch.softmax(model(x), dim=-1)[:, 1].numpy() >= 0.5
    positives = labels.astype(bool)
    stats = {
        "queries": int(len(labels)),
        "positives": int(positives.sum()),
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "train_fire_rate": float(fire.mean()),
        "train_precision": float((fire & positives).sum() / max(fire.sum(), 1)),
        "train_recall": float((fire & positives).sum() / max(positives.sum(), 1)),
    }
    return TrainedGate(model, 0.5, stats)
