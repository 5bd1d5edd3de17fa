"""How the answer is ordered: items by stage-one score, then re-ordered by the fusion with geometric scores.

This is the one ranking path: ``IdentifyEngine`` (serving and ``roboeye eval``),
the ablation and gate training all call ``rank_items``. Fusions of the 2D score
s and the geometric score g of the 2D top K references (the pool):

- ``linear``: each reference scores ``(1-w)*s + w*g`` (g = 0 outside the pool), an
  item its best reference; ``w = 1`` is the geometric order within the pool;
- ``rrf``: reciprocal-rank fusion, ``1/(k + 2D rank) + 1/(k + geometric rank)``
  over the pool's items, ``1/(k + 2D rank)`` for the others;
- ``learned``: a logistic re-scorer over ``item_features`` of each pool item, whose
  output is the probability that the item is the true one; items outside the pool
  follow in 2D order with score 0.

Where the words on the pack were read (``roboeye.text``), every fusion adds
``text_weight * (t - t_best)`` to each pool item's score, t in [-1, 1] its text evidence (the
item's own words seen raise it, a pool sibling's words that the item lacks lower it) and t_best
the best of its pool siblings' and its own (``CatalogText.ranking_evidence``): the words re-order
siblings, and lift no item over another brand's. The items carry their text evidence whatever the
weight: the verdict reads it.

Stage two verifies only the pool references whose 2D score lies within the bundle's pool margin of
the best one (``verified``; the others keep g = 0 and stay in the pool), unless the words are read.

Ties keep the 2D order. Legend: R references searched (2D order), G references
with a geometric score (the first G of them), I items.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from roboeye.errors import BundleError
from roboeye.text import CatalogText, TextMatch

FusionKind = Literal["linear", "rrf", "learned"]
FUSION_KINDS: tuple[FusionKind, ...] = get_args(FusionKind)
ITEM_FEATURES = ("score_2d", "lead_of_2d_top", "log_rank_2d", "geometric", "lead_of_geometric_top")


@dataclass(frozen=True)
class Fusion:
    kind: FusionKind = "linear"
    weight: float = 0.5  # linear: w
    rrf_k: float = 10.0  # rrf: k
    coefficients: tuple[float, ...] = ()  # learned: one per ITEM_FEATURES, then the bias
    text_weight: float = 0.0  # every kind: the weight of the pool items' text evidence (0: words unread)

    @property
    def weighs_text(self) -> bool:
        return self.text_weight > 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.text_weight <= 10.0:
            raise ValueError(f"the text weight must be in [0, 10], got {self.text_weight}")
        if self.kind not in FUSION_KINDS:
            raise ValueError(f"unknown fusion kind {self.kind!r}; known: {', '.join(FUSION_KINDS)}")
        if self.kind == "linear" and not 0.0 <= self.weight <= 1.0:
            raise ValueError(f"the linear fusion weight must be in [0, 1], got {self.weight}")
        if self.kind == "learned" and len(self.coefficients) != len(ITEM_FEATURES) + 1:
            raise ValueError(
                f"the learned fusion needs {len(ITEM_FEATURES) + 1} coefficients, "
                f"got {len(self.coefficients)}"
            )

    def describe(self) -> str:
        if self.kind == "linear":
            name = "geometric order" if self.weight == 1.0 else f"fused w={self.weight:g}"
        else:
            name = f"rrf k={self.rrf_k:g}" if self.kind == "rrf" else "learned re-scorer"
        return f"{name} + text {self.text_weight:g}" if self.weighs_text else name

    def as_dict(self) -> dict[str, Any]:
        text = {"text_weight": self.text_weight} if self.weighs_text else {}  # older readers: no key
        if self.kind == "linear":
            return {"kind": "linear", "weight": self.weight, **text}
        if self.kind == "rrf":
            return {"kind": "rrf", "rrf_k": self.rrf_k, **text}
        coefficients = list(self.coefficients)
        return {"kind": "learned", "features": list(ITEM_FEATURES), "coefficients": coefficients, **text}

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> Fusion:
        """The bundle's ``rerank.fusion`` block (``as_dict``), checked."""
        try:
            if spec.get("kind") == "learned" and list(spec.get("features", ())) != list(ITEM_FEATURES):
                raise ValueError(f"its features {spec.get('features')} are not {list(ITEM_FEATURES)}")
            return cls(
                kind=spec["kind"],
                weight=float(spec.get("weight", 0.5)),
                rrf_k=float(spec.get("rrf_k", 10.0)),
                coefficients=tuple(float(c) for c in spec.get("coefficients", ())),
                text_weight=float(spec.get("text_weight", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"the bundle's fusion {spec!r} is not valid: {exc}") from None


@dataclass
class RankedItem:
    item_id: str
    score: float  # the final score: the 2D score when nothing was re-ranked
    score_2d: float  # of the item's best reference
    geometric_score: float | None  # best over the item's pool references; None outside the pool
    rank_2d: int  # 1-based
    reference: int  # the reference the score comes from
    text: TextMatch | None = None  # the words read on the query against the item's; None: not read


def verified(scores_2d: np.ndarray, margin: float | None) -> np.ndarray:
    """(K,) bool: which references of a pool (2D scores in stage one's order, best first) stage two
    verifies: those within ``margin`` of the best (None: all)."""
    scores = np.asarray(scores_2d, np.float64)
    if margin is None or not len(scores):
        return np.ones(len(scores), bool)
    return scores >= scores[0] - margin


def _two_d_items(
    ref_scores: np.ndarray, ref_ids: np.ndarray, item_of_reference: np.ndarray, geo: np.ndarray
) -> list[RankedItem]:
    """Items in order of their best reference, with the best geometric score of their pool references."""
    items: dict[str, RankedItem] = {}
    for position, (score, ref) in enumerate(zip(ref_scores.tolist(), ref_ids.tolist(), strict=True)):
        item_id = item_of_reference[ref]
        item = items.get(item_id)
        if item is None:
            item = items[item_id] = RankedItem(item_id, score, score, None, len(items) + 1, ref)
        if position < len(geo):
            g = float(geo[position])
            item.geometric_score = g if item.geometric_score is None else max(item.geometric_score, g)
    return list(items.values())


def item_features(items: Sequence[RankedItem]) -> np.ndarray:
    """(P, len(ITEM_FEATURES)) features of the pool's items (those with a geometric score), in 2D order."""
    pool = [item for item in items if item.geometric_score is not None]
    if not pool:
        return np.zeros((0, len(ITEM_FEATURES)))
    top_2d, top_geo = items[0].score_2d, max(item.geometric_score for item in pool)
    rows = [
        [i.score_2d, top_2d - i.score_2d, np.log(i.rank_2d), i.geometric_score, top_geo - i.geometric_score]
        for i in pool
    ]
    return np.array(rows, np.float64)


def sigmoid(x: np.ndarray | float) -> np.ndarray:
    """The logistic function, clipped so that no logit overflows ``np.exp``."""
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50, 50)))


def learned_probabilities(features: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """(P,) probabilities that each pool item is the true one, from (P, F) ``item_features``."""
    c = np.asarray(coefficients, np.float64)
    return sigmoid(features @ c[:-1] + c[-1])


def rank_items(
    ref_scores: np.ndarray,
    ref_ids: np.ndarray,
    item_of_reference: np.ndarray,
    geo: np.ndarray | None = None,
    fusion: Fusion | None = None,
    text: Mapping[str, TextMatch] | None = None,
    catalog_text: CatalogText | None = None,
) -> list[RankedItem]:
    """All items of the R searched references, in answer order.

    ``ref_scores`` (R,) descending and ``ref_ids`` (R,) are stage one's references; ``geo``
    (G,) the geometric scores of the first G of them (None or empty: the 2D order); ``text``
    the pool items' text evidence (None: the words were not read), scored against
    ``catalog_text``, whose siblings it ranks by where the fusion weighs the words.
    """
    geo = np.zeros(0) if geo is None else np.asarray(geo, np.float64)
    if len(geo) > len(ref_ids):
        raise ValueError(f"{len(geo)} geometric scores for {len(ref_ids)} references")
    items = _two_d_items(ref_scores, ref_ids, item_of_reference, geo)
    for item in items:
        item.text = (text or {}).get(item.item_id) if item.geometric_score is not None else None
    if not len(geo) or fusion is None:
        return items
    if fusion.kind == "linear":
        w = fusion.weight
        fused = (1 - w) * np.asarray(ref_scores, np.float64)
        fused[: len(geo)] += w * geo
        by_id = {item.item_id: item for item in items}
        best: dict[str, float] = {}
        for score, ref in zip(fused.tolist(), ref_ids.tolist(), strict=True):
            item_id = item_of_reference[ref]
            if item_id not in best or score > best[item_id]:
                best[item_id] = score
                by_id[item_id].reference = ref
        for item in items:
            item.score = best[item.item_id]
    elif fusion.kind == "rrf":
        pool = [item for item in items if item.geometric_score is not None]
        geo_rank = {it.item_id: r for r, it in enumerate(sorted(pool, key=lambda i: -i.geometric_score), 1)}
        for item in items:
            item.score = 1.0 / (fusion.rrf_k + item.rank_2d)
            if item.item_id in geo_rank:
                item.score += 1.0 / (fusion.rrf_k + geo_rank[item.item_id])
    else:
        probabilities = iter(learned_probabilities(item_features(items), fusion.coefficients).tolist())
        for item in items:
            item.score = next(probabilities) if item.geometric_score is not None else 0.0
    read = {item.item_id: item.text for item in items if item.text is not None} if fusion.weighs_text else {}
    if read:
        if catalog_text is None:
            raise ValueError("ranking by the words needs the catalog's text they were scored against")
        shift = catalog_text.ranking_evidence(read)
        for item in items:
            item.score += fusion.text_weight * shift.get(item.item_id, 0.0)
    return sorted(items, key=lambda item: -item.score)  # stable: 2D order on ties
