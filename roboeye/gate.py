"""The re-ranking gate of the RoboEye paper ("3D-feature-awareness" module) and its training.

From the query's 2D embedding it predicts whether geometric re-ranking of the
2D top K will improve the answer. Labels follow the M3AT rule: positive when
the MRR after re-ranking beats the 2D MRR (the paper); the published code's
variant scores each ranking by 0.5*hit@1 + 0.3*hit@2 + 0.2*hit@3 and is
positive when re-ranking raises that by more than 0.01. Training holds out
part of the queries for early stopping and for choosing the decision
threshold that maximises Recall@1 within a fire-rate budget.
Legend: B queries, D embedding dim.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch
from torch import nn

from roboeye.errors import BundleError

GATE_FILE = "gate.pt"


class GateNet(nn.Module):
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


def topk_score(ranked_items: list[str], true_item: str) -> float:
    """The published code's per-query score: 0.5*hit@1 + 0.3*hit@2 + 0.2*hit@3 (hit@k = in the first k)."""
    return sum(w for k, w in ((1, 0.5), (2, 0.3), (3, 0.2)) if true_item in ranked_items[:k])


def topk_label(ranked_2d: list[str], ranked_reranked: list[str], true_item: str, margin: float = 0.01) -> int:
    """Published-code rule: 1 when re-ranking raises ``topk_score`` by more than ``margin``."""
    return int(topk_score(ranked_reranked, true_item) - topk_score(ranked_2d, true_item) > margin)


LabelRule = Literal["mrr", "topk"]  # the paper's rule, the published code's
LABEL_RULES: dict[LabelRule, Callable[[list[str], list[str], str], int]] = {
    "mrr": mrr_label,
    "topk": topk_label,
}


def choose_threshold(
    probabilities: np.ndarray, hit_never: np.ndarray, hit_always: np.ndarray, max_fire_rate: float
) -> tuple[float, dict[str, float]]:
    """The threshold maximising Recall@1 of the gated policy with fire rate <= ``max_fire_rate``.

    ``hit_never`` / ``hit_always``: (B,) 0/1, the true item is first without / with re-ranking.
    Ties go to the lower fire rate (cheaper). Returns the threshold and its figures on these queries.
    """
    p = np.asarray(probabilities, np.float64)
    never, always = np.asarray(hit_never, bool), np.asarray(hit_always, bool)
    best: tuple[float, float, float] | None = None  # (recall@1, -fire rate, threshold)
    for t in np.unique(np.concatenate([p, [1.0 + 1e-6]])):
        fire = p >= t
        if fire.mean() > max_fire_rate + 1e-9:
            continue
        candidate = (float(np.where(fire, always, never).mean()), -float(fire.mean()), float(t))
        if best is None or candidate[:2] > best[:2]:
            best = candidate
    assert best is not None  # the never-fire threshold always fits the budget
    recall, neg_fire, threshold = best
    return threshold, {
        "recall@1": recall,
        "fire_rate": -neg_fire,
        "recall@1_never": float(never.mean()),
        "recall@1_always": float(always.mean()),
    }


GateInput = Literal["embedding", "embedding+margin", "embedding+profile", "profile"]
GATE_INPUTS: tuple[GateInput, ...] = get_args(GateInput)
PROFILE_DEPTH = 8  # items of the 2D score profile the "embedding+profile" gate sees


def gate_input(kind: GateInput, embedding: np.ndarray, item_scores_2d: Sequence[float]) -> np.ndarray:
    """What the gate sees for one query.

    "embedding" is the paper's input, the fused query embedding (D,).
    "embedding+margin" appends stage-one evidence, the top item's 2D score and
    its lead over the second, scaled x10 to the embedding's range: (D + 2,).
    "embedding+profile" appends the top item's 2D score and its lead over each of
    the next PROFILE_DEPTH - 1 items, x10: (D + PROFILE_DEPTH,). A flat profile
    (look-alikes close behind) is where geometry can change the answer.
    "profile" is that profile alone, (PROFILE_DEPTH,): for evidence from several embedders whose
    spaces differ (``indexer.cross_fit``).
    """
    if kind == "embedding":
        return np.asarray(embedding, np.float32)
    depth = 2 if kind == "embedding+margin" else PROFILE_DEPTH
    top = np.zeros(depth)  # a gallery of fewer items: the missing ones score 0 (nothing to confuse)
    scores = np.asarray(item_scores_2d[:depth], np.float64)
    top[: len(scores)] = scores
    profile = np.concatenate([top[:1], top[0] - top[1:]])
    if kind == "profile":
        return (10 * profile).astype(np.float32)
    return np.concatenate([embedding, 10 * profile]).astype(np.float32)


def gate_input_dim(kind: GateInput, embedding_dim: int) -> int:
    if kind == "profile":
        return PROFILE_DEPTH
    return embedding_dim + {"embedding": 0, "embedding+margin": 2, "embedding+profile": PROFILE_DEPTH}[kind]


def margin_2d(item_scores_2d: Sequence[float]) -> float:
    """The top item's 2D lead over the second (1 when there is no second)."""
    return float(item_scores_2d[0] - item_scores_2d[1]) if len(item_scores_2d) > 1 else 1.0


@dataclass
class MarginRule:
    """The label-free gate: re-rank when stage one's top item leads the second by at most ``max_margin``.

    What gate training publishes when its evidence cannot teach a learned gate: a
    small lead is where look-alikes sit and re-ranking can change the answer.
    """

    max_margin: float
    stats: dict[str, Any]

    def fires(self, item_scores_2d: Sequence[float]) -> tuple[bool, float]:
        """(fire, margin): the margin stands where a learned gate gives its probability."""
        margin = margin_2d(item_scores_2d)
        return margin <= self.max_margin, margin


@dataclass
class GateTrainingConfig:
    positive_weight: float = 4.0  # class weights [1, positive_weight]
    hidden: int = 64
    epochs: int = 60  # upper bound; early stopping on the held-out queries ends it sooner
    patience: int = 8  # epochs without a better held-out loss before stopping
    holdout_share: float = 0.25  # training queries held out for early stopping and the threshold
    min_holdout: int = 20  # fewer held-out queries than this: cross-fitted folds instead of one hold-out
    folds: int = 4  # cross-fitting: each fold's probabilities come from a gate trained on the others
    max_fire_rate: float = 0.5  # the threshold keeps the fire rate at most this
    batch_size: int = 32
    learning_rate: float = 1e-3
    weight_decay: float = 0.05
    label_rule: LabelRule = "mrr"  # "mrr" (the paper) or "topk" (the published code)
    input_kind: GateInput = "embedding+profile"  # or "embedding", the paper's input alone (see gate_input)
    # the re-ranking settings gate training chooses first, by ALWAYS Recall@1 on the same queries
    pool_sizes: tuple[int, ...] = (4, 8, 16, 32)
    fusion_weights: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5, 0.75, 1.0)
    # then the pool margin: stage two verifies the pool references within it of the best 2D score
    # (cosine units; indexer.calibration.choose_pool_margin); () verifies them all
    pool_margins: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    # evidence that cannot teach a gate: 2D Recall@1 this high (photos like the embedder's own), or
    # fewer queries than this whose top-1 correctness re-ranking changes
    max_teachable_recall: float = 0.98
    min_changed_queries: int = 20
    # what is published then
    # the margin rule's fire budget (None: max_fire_rate); it fires on the share of the calibration
    # queries that keeps it beyond chance (indexer.calibration.budgeted_share)
    fallback_fire_rate: float | None = None
    fallback_pool_size: int = 8  # K and w when the evidence cannot choose them either
    fallback_fusion_weight: float = 0.1  # the weight that lowered Recall@1 on no development protocol
    # calibration queries the embedder was fitted on get out-of-fold evidence from embedders fitted on
    # this many folds of them (indexer.cross_fit); 0 leaves them out
    cross_fit_folds: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.label_rule not in LABEL_RULES:
            raise ValueError(f"unknown label rule {self.label_rule!r}; known: {', '.join(LABEL_RULES)}")
        if self.input_kind not in GATE_INPUTS:
            raise ValueError(f"unknown gate input {self.input_kind!r}; known: {', '.join(GATE_INPUTS)}")
        if any(not margin >= 0 for margin in self.pool_margins):
            raise ValueError(f"pool margins must be numbers >= 0, got {list(self.pool_margins)}")


@dataclass
class TrainedGate:
    model: GateNet
    threshold: float  # fire when P(re-rank) >= threshold
    stats: dict[str, Any]
    input_kind: GateInput = "embedding"

    def fires(self, features: np.ndarray) -> tuple[bool, float]:
        """(fire, P(re-rank helps)) for one query's ``gate_input`` features."""
        probability = self.probability(features)
        return probability >= self.threshold, probability

    def probability(self, features: np.ndarray) -> float:
        """P(re-rank helps) for one query's ``gate_input`` features."""
        with torch.inference_mode():
            logits = self.model(torch.from_numpy(np.ascontiguousarray(features, np.float32)).reshape(1, -1))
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
                "input_kind": self.input_kind,
            },
            buffer,
        )
        return buffer.getvalue()

    @classmethod
    def load(cls, path: Path, embedding_dim: int) -> TrainedGate:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            model = GateNet(int(blob["dim"]), int(blob["hidden"]))
            model.load_state_dict(blob["state_dict"])
        except (OSError, RuntimeError, KeyError) as exc:
            raise BundleError(f"cannot load the gate from {path}: {exc}") from None
        kind = blob.get("input_kind", "embedding")
        if kind not in GATE_INPUTS:
            raise BundleError(f"the gate in {path} takes {kind!r} input; known: {', '.join(GATE_INPUTS)}")
        if int(blob["dim"]) != gate_input_dim(kind, embedding_dim):
            raise BundleError(
                f"the gate in {path} takes {blob['dim']}-d {kind!r} input, "
                f"the catalog embeds {embedding_dim}-d"
            )
        model.eval()
        return cls(model, float(blob["threshold"]), dict(blob["stats"]), kind)


@contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    """Tiny models train many times faster on one thread than with OpenMP workers waiting on a busy core."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _split(count: int, config: GateTrainingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train / held-out index split; held-out empty when it would be smaller than ``min_holdout``."""
    order = np.random.default_rng(config.seed).permutation(count)
    held = int(round(count * config.holdout_share))
    if held < config.min_holdout or count - held < 1:
        return np.sort(order), np.zeros(0, np.int64)
    return np.sort(order[held:]), np.sort(order[:held])


@dataclass
class _Fit:
    model: GateNet
    losses: list[float]
    best_epoch: int  # 0-based; the last epoch without a held-out part
    best_loss: float | None


def _fit(
    x: torch.Tensor, y: torch.Tensor, held_x: torch.Tensor, held_y: torch.Tensor,
    config: GateTrainingConfig, epochs: int,
) -> _Fit:  # fmt: skip
    """AdamW for up to ``epochs``; with a held-out part, early stopping keeps its best epoch's weights."""
    torch.manual_seed(config.seed)
    model = GateNet(x.shape[1], config.hidden)
    loss_fn = nn.CrossEntropyLoss(weight=torch.tensor([1.0, config.positive_weight]))
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    generator = torch.Generator().manual_seed(config.seed)
    losses: list[float] = []
    best_state, best_loss, best_epoch = None, float("inf"), epochs - 1
    for epoch in range(epochs):
        model.train()
        epoch_loss = 0.0
        for batch in torch.randperm(len(x), generator=generator).split(config.batch_size):
            optimiser.zero_grad()
            loss = loss_fn(model(x[batch]), y[batch])
            loss.backward()
            optimiser.step()
            epoch_loss += loss.item() * len(batch)
        losses.append(epoch_loss / len(x))
        if len(held_x):
            model.eval()
            with torch.inference_mode():
                held_loss = float(loss_fn(model(held_x), held_y))
            if held_loss < best_loss - 1e-4:
                best_loss, best_epoch = held_loss, epoch
                best_state = {k: v.clone() for k, v in model.state_dict().items()}
            elif epoch - best_epoch >= config.patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    else:
        best_epoch = len(losses) - 1
    model.eval()
    return _Fit(model, losses, best_epoch, best_loss if len(held_x) else None)


def _probabilities(model: GateNet, x: torch.Tensor) -> np.ndarray:
    with torch.inference_mode():
        return torch.softmax(model(x), dim=-1)[:, 1].numpy()


@_torch_threads(1)
def train_gate(
    features: np.ndarray,
    labels: np.ndarray,
    config: GateTrainingConfig,
    hits: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrainedGate:
    """AdamW on (B, D) features and (B,) 0/1 labels: class-weighted cross-entropy, shuffled mini-batches.

    A seeded share of the queries is held out: training stops when their weighted
    loss has not improved for ``patience`` epochs (the best epoch's weights are
    kept), and, given ``hits`` = (hit@1 without, hit@1 with re-ranking) per query,
    the threshold is the one maximising their Recall@1 within ``max_fire_rate``.
    When that share would be under ``min_holdout`` queries, the gate is cross-fitted
    instead: each of ``folds`` folds gets probabilities from a gate trained (with early
    stopping) on the others, the threshold is chosen on those out-of-fold
    probabilities, and the published gate is trained on all queries for the folds'
    median best epoch count. Without hits the threshold is 0.5.
    """
    if len(features) != len(labels) or len(features) == 0:
        raise ValueError(
            f"need matching non-empty features and labels, got {len(features)} and {len(labels)}"
        )
    x_all = torch.from_numpy(np.ascontiguousarray(features, np.float32))
    y_all = torch.from_numpy(np.asarray(labels, np.int64))
    train_idx, held_idx = _split(len(x_all), config)
    cross_fitted = not len(held_idx) and len(x_all) >= 2 * config.folds
    if cross_fitted:
        folds = np.array_split(np.random.default_rng(config.seed).permutation(len(x_all)), config.folds)
        probabilities, best_epochs = np.zeros(len(x_all)), []
        for held in folds:
            rest = np.setdiff1d(np.arange(len(x_all)), held)
            fold = _fit(x_all[rest], y_all[rest], x_all[held], y_all[held], config, config.epochs)
            probabilities[held] = _probabilities(fold.model, x_all[held])
            best_epochs.append(fold.best_epoch + 1)
        epochs = int(np.median(best_epochs))
        fit = _fit(x_all, y_all, x_all[:0], y_all[:0], config, epochs)
        chosen, chosen_on = np.arange(len(x_all)), f"out-of-fold ({config.folds} folds, {epochs} epochs)"
    else:
        fit = _fit(
            x_all[train_idx], y_all[train_idx], x_all[held_idx], y_all[held_idx], config, config.epochs
        )
        probabilities = _probabilities(fit.model, x_all)
        chosen = held_idx if len(held_idx) else np.arange(len(x_all))
        chosen_on = "held_out" if len(held_idx) else "training (too few queries to hold out)"
    model, losses, best_epoch = fit.model, fit.losses, fit.best_epoch
    threshold, selection = 0.5, {}
    if hits is not None:
        threshold, selection = choose_threshold(
            probabilities[chosen], hits[0][chosen], hits[1][chosen], config.max_fire_rate
        )
        selection["on"] = chosen_on
    fire = _probabilities(model, x_all[train_idx]) >= threshold
    positives = np.asarray(labels, bool)[train_idx]
    stats = {
        "queries": int(len(labels)),
        "held_out": int(len(held_idx)),
        "cross_fitted_folds": config.folds if cross_fitted else 0,
        "positives": int(np.asarray(labels, bool).sum()),
        "label_rule": config.label_rule,
        "input_kind": config.input_kind,
        "epochs_run": len(losses),
        "best_epoch": best_epoch + 1,
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "held_out_loss_best": fit.best_loss,
        "train_fire_rate": float(fire.mean()),
        "train_precision": float((fire & positives).sum() / max(fire.sum(), 1)),
        "train_recall": float((fire & positives).sum() / max(positives.sum(), 1)),
        "threshold_selection": selection,
    }
    if len(held_idx):
        held_fire = probabilities[held_idx] >= threshold
        held_pos = np.asarray(labels, bool)[held_idx]
        stats["held_out_fire_rate"] = float(held_fire.mean())
        stats["held_out_precision"] = float((held_fire & held_pos).sum() / max(held_fire.sum(), 1))
        stats["held_out_recall"] = float((held_fire & held_pos).sum() / max(held_pos.sum(), 1))
    return TrainedGate(model, float(threshold), stats, config.input_kind)
