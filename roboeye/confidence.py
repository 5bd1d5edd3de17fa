"""The answer's calibrated confidence and its verdict: identified, ambiguous, or not in the catalog.

A ``Calibrator`` holds one calibrated head per claim "the true item is among the first m answered
items", m = 1..MAX_LISTED. Each head is a logistic model over ``answer_features`` of the answer
(stage one's top score and lead, that score over how alike the item's own catalog views are, the
geometric score and lead of the claimed items, the words' evidence, whether re-ranking ran),
optionally followed by an isotonic map of its logit; gate training fits it on calibration evidence
that includes items left out of the catalog (labels: the true item is among the first m, never for
an unknown item) and chooses the operating point ``threshold`` for a target precision of IDENTIFIED
answers.

Two sets of heads answer the same claims: ``heads`` on the features gate training was asked for (all
of them by default) and ``relative_heads`` on ``RELATIVE_FEATURES``, which read no absolute 2D score.
A new camera lowers the absolute scores: heads that read them grow cautious there, and sharp where
the photos look like calibration's; the relative heads hold across cameras. A claim's confidence is
the more confident of the two. The evidence of absence is placed on the relative heads' scale (gate
training sets ``absent_threshold`` on their claims), so a known item's photo from another camera is
not taken for an unknown item's; the absolute heads can only hold it back: an answer whose claims
either set vouches for is not of an item the catalog lacks.

The verdict at a minimum confidence t (the request's, or the bundle's threshold):
IDENTIFIED when head 1 (the answer's ``confidence``) reaches t and the words settle it
(``words_settle``): where the top item is told by its printed words (``CatalogText.told_by_words``),
some of them were seen on the query, and where it has siblings in contention (items of its words,
``roboeye.identify.siblings_in_contention``), the words read favour it over them
(``words_confirm``); otherwise
AMBIGUOUS, listing the first m items, for the smallest m >= 2 whose head reaches
t; otherwise NOT_IN_CATALOG only on evidence of absence: the answer's ``in_catalog``
(its most confident claim, of either set of heads: an answer sure of its items is of an item the
catalog holds) is at most ``absent_threshold``,
the operating point at which calibration's answers of items left out of the catalog reached the
target precision of NOT_IN_CATALOG; otherwise AMBIGUOUS, listing the first MAX_LISTED items: not
sure is not "not ours". An AMBIGUOUS answer says why (``Ambiguity``): LABEL where head 1 reached t
and the words did not settle it, CANDIDATES where a head m >= 2 reached it, UNSURE otherwise.
A calibrator that saw no unknown item has no ``absent_threshold`` and never
answers NOT_IN_CATALOG (but for an answer with no item at all). A bundle without a calibrator
answers with verdict UNSPECIFIED and no confidence.
Legend: I answered items, F = len(ANSWER_FEATURES).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from roboeye.answers import Ambiguity, Verdict
from roboeye.errors import BundleError
from roboeye.ranking import RankedItem, sigmoid
from roboeye.text import tells_apart

ANSWER_FEATURES = (
    "score_2d",
    "lead_2d",
    "geometric",
    "lead_geometric",
    "reranked",
    "over_siblings_2d",
    "text",
    "lead_text",
)
# Every feature but the absolute 2D scores (``score_2d``, ``over_siblings_2d``), which a new camera
# moves first: heads that read them took a known item's photo from another camera for an unknown
# item's (coil100, calibrated on clean photos: 0.17-0.50 of known items' shifted photos sent to
# NOT_IN_CATALOG under JPEG 30, blur, a colour cast; 0.01-0.11 without them; README, "Confidence
# under a camera shift"). The relative heads read these, and only they give evidence of absence.
RELATIVE_FEATURES = tuple(name for name in ANSWER_FEATURES if name not in ("score_2d", "over_siblings_2d"))
MAX_LISTED = 3  # an AMBIGUOUS answer lists at most this many items
# The bucket bounds (Prometheus ``le``) of the answers' top 2D score and confidence, both in the
# embed-gate's histograms and in the calibration's record of them, so live answers can be
# compared with calibration's (a new camera moves the 2D scores first).
TOP_SCORE_2D_BUCKETS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
CONFIDENCE_BUCKETS = (0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99, 0.999, 1.0)
UNREACHABLE = math.nextafter(1.0, 2.0)  # a threshold no probability reaches: never IDENTIFIED


def answer_features(
    items: Sequence[RankedItem], listed: int, reranked: bool, sibling_similarity: np.ndarray
) -> np.ndarray:
    """(F,) features of the claim "the true item is among the first ``listed`` of ``items``".

    ``items`` is the whole answer in its final order. The leads compare the claimed items
    with the best of the others (2D over all searched items; geometric over the re-ranked
    pool). Without re-ranking the geometric features are 0. ``over_siblings_2d``: the best
    claimed 2D score minus its reference's ``sibling_similarity`` (``CatalogIndex``), so that
    an item whose catalog views are far apart is not taken for one the catalog lacks. ``text``:
    the best text evidence of the claimed items, and its lead over the others' (0 where unread).
    """
    head, rest = items[:listed], items[listed:]
    best = max(head, key=lambda i: i.score_2d, default=None)
    top_2d = best.score_2d if best else 0.0
    over_siblings = top_2d - float(sibling_similarity[best.reference]) if best else 0.0
    next_2d = max((i.score_2d for i in rest), default=0.0)
    geo_head = geo_rest = 0.0
    if reranked:
        geo_head = max((i.geometric_score for i in head if i.geometric_score is not None), default=0.0)
        geo_rest = max((i.geometric_score for i in rest if i.geometric_score is not None), default=0.0)
    text_head = max((i.text.score for i in head if i.text is not None), default=0.0)
    text_rest = max((i.text.score for i in rest if i.text is not None), default=0.0)
    return np.array(
        [
            top_2d, top_2d - next_2d, geo_head, geo_head - geo_rest, float(reranked), over_siblings,
            text_head, text_head - text_rest,
        ],
        np.float64,
    )  # fmt: skip


def words_confirm(items: Sequence[RankedItem], siblings: Sequence[str]) -> bool:
    """Whether the words read on the query tell the top item from each of its ``siblings`` (items
    that share words with it): some of its own words were seen and none of a sibling's that it
    lacks, and each sibling lacks one of the top item's words that was seen (``tells_apart``).
    Never when the words were not read: a higher text score alone is not enough, since a
    catalog's record of a pack's words is partial."""
    if not words_shown(items):
        return False
    top = items[0].text
    return all(i.text is not None and tells_apart(top, i.text) for i in items if i.item_id in siblings)


def words_shown(items: Sequence[RankedItem]) -> bool:
    """Whether the words read on the query show some of the top item's own and none of a sibling's
    that it lacks."""
    top = items[0].text if items else None
    return top is not None and bool(top.matched) and not top.contradicting


def words_settle(items: Sequence[RankedItem], siblings: Sequence[str], by_words: bool = False) -> bool:
    """Whether the words let the top item be IDENTIFIED: where its printed words tell it from the
    catalog (``by_words``), some of them were seen on the query (``words_shown``: a label not read
    is not checked); and it has no sibling in contention, or the words read tell it from each of
    them (``words_confirm``)."""
    if by_words and not words_shown(items):
        return False
    return not siblings or words_confirm(items, siblings)


def cumulative_counts(values: Sequence[float], bounds: Sequence[float]) -> list[int]:
    """How many ``values`` are at most each bound (a Prometheus histogram's ``le`` buckets)."""
    ordered = np.sort(np.asarray(values, np.float64))
    return [int(n) for n in np.searchsorted(ordered, np.asarray(bounds, np.float64), side="right")]


@dataclass(frozen=True)
class ConfidenceConfig:
    """How gate training fits the calibrator (``indexer/confidence_training.py``)."""

    features: tuple[str, ...] = ANSWER_FEATURES  # of ANSWER_FEATURES, those the heads read
    # those the relative heads read (``Calibrator.relative_heads``); () or the same as ``features``: none
    relative_features: tuple[str, ...] = RELATIVE_FEATURES
    target_precision: float = 0.99  # of IDENTIFIED answers, at the published operating point
    absent_precision: float = 0.95  # of NOT_IN_CATALOG answers: the share of them truly not in the catalog
    # the share of production's queries whose item the catalog lacks (new SKUs not yet indexed, a wrong
    # tote), that NOT_IN_CATALOG's precision is weighed to: calibration's own mix is the protocol's
    # choice, and its left-out answers make half of it; in a calibration without unknown items, the
    # weight of the left-out answers in the heads' fit (``indexer.confidence_training.with_stand_ins``)
    expected_unknown_share: float = 0.1
    folds: int = 5  # out-of-fold evidence for the method choice and the operating point
    min_queries: int = 20  # fewer calibration queries: no calibrator is published
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.target_precision <= 1.0:
            raise ValueError(f"the target precision must be in (0, 1], got {self.target_precision}")
        if not 0.0 < self.absent_precision <= 1.0:
            raise ValueError(f"the NOT_IN_CATALOG precision must be in (0, 1], got {self.absent_precision}")
        share = self.expected_unknown_share
        if not 0.0 < share < 1.0:
            raise ValueError(f"the expected unknown share must be in (0, 1), got {share}")
        if self.folds < 2:
            raise ValueError(f"out-of-fold evidence needs at least 2 folds, got {self.folds}")


@dataclass(frozen=True)
class Head:
    """P(the true item is among the first ``listed`` answered items)."""

    listed: int
    mean: tuple[float, ...]  # feature standardisation, one per feature of its calibrator
    scale: tuple[float, ...]
    coefficients: tuple[float, ...]  # logistic over the standardised features, then the bias
    isotonic: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # (logits, probabilities) knots

    def logits(self, features: np.ndarray) -> np.ndarray:
        """(B,) logistic logits of (B, F) features."""
        c = np.asarray(self.coefficients)
        return ((features - np.asarray(self.mean)) / np.asarray(self.scale)) @ c[:-1] + c[-1]

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """(B,) calibrated probabilities of (B, F) features."""
        z = self.logits(np.atleast_2d(features))
        if self.isotonic is None:
            return sigmoid(z)
        return np.interp(z, np.asarray(self.isotonic[0]), np.asarray(self.isotonic[1]))

    def as_dict(self) -> dict[str, Any]:
        return {
            "listed": self.listed,
            "method": "logistic" if self.isotonic is None else "isotonic",
            "mean": list(self.mean),
            "scale": list(self.scale),
            "coefficients": list(self.coefficients),
            "isotonic": None if self.isotonic is None else [list(self.isotonic[0]), list(self.isotonic[1])],
        }

    @classmethod
    def from_dict(cls, spec: dict[str, Any], f: int) -> Head:
        """``f``: how many features its calibrator has."""
        if not isinstance(spec, dict):
            raise ValueError(f"a head is {spec!r}, not a mapping")
        isotonic = spec.get("isotonic")
        head = cls(
            int(spec["listed"]),
            _finite(spec["mean"], "a head's means"),
            _finite(spec["scale"], "a head's scales"),
            _finite(spec["coefficients"], "a head's coefficients"),
            None
            if isotonic is None
            else (_finite(isotonic[0], "isotonic logits"), _finite(isotonic[1], "isotonic probabilities")),
        )
        if len(head.mean) != f or len(head.scale) != f or len(head.coefficients) != f + 1:
            raise ValueError(f"a head of {f} features needs {f} means and scales and {f + 1} coefficients")
        if min(head.scale) <= 0.0:
            raise ValueError(f"a head's scales must be positive, got {list(head.scale)}")
        if head.isotonic is not None:
            logits, probabilities = head.isotonic
            if len(logits) != len(probabilities) or not logits:
                raise ValueError("the isotonic knots need as many logits as probabilities, at least one")
            if np.any(np.diff(logits) < 0) or not all(0.0 <= p <= 1.0 for p in probabilities):
                raise ValueError("the isotonic knots need ascending logits and probabilities in [0, 1]")
        return head


@dataclass
class Assessment:
    """What the calibrator says of one answer."""

    verdict: Verdict = Verdict.UNSPECIFIED
    confidence: float | None = None  # P(the top item is the true one); None without a calibrator
    listed_confidences: tuple[float, ...] = ()  # P(the true item is among the first m), m = 1..MAX_LISTED
    threshold: float | None = None  # the minimum confidence the verdict was given at
    ambiguous_item_ids: list[str] = field(default_factory=list)  # AMBIGUOUS: the items too close to call
    ambiguity: Ambiguity = Ambiguity.UNSPECIFIED  # AMBIGUOUS: why
    in_catalog: float | None = None  # how sure the calibrator is that the catalog holds the item


def head_probabilities(
    heads: Sequence[Head], names: Sequence[str], features: np.ndarray
) -> tuple[float, ...]:
    """Each head's probability of its claim, the heads reading the features ``names`` of
    (len(heads), F) ``features``, one row per claim."""
    columns = [ANSWER_FEATURES.index(name) for name in names]
    return tuple(float(h.probabilities(f[columns])[0]) for h, f in zip(heads, features, strict=True))


def check_features(features: Sequence[str]) -> tuple[str, ...]:
    """``features`` as a tuple, if they are distinct ones of ANSWER_FEATURES."""
    unknown = [name for name in features if name not in ANSWER_FEATURES]
    if unknown or len(set(features)) != len(features) or not features:
        raise ValueError(f"the features {list(features)} are not distinct ones of {ANSWER_FEATURES}")
    return tuple(features)


@dataclass(frozen=True)
class Calibrator:
    heads: tuple[Head, ...]  # listed = 1, 2, ..., in order
    threshold: float  # the bundle's operating point: IDENTIFIED when confidence >= threshold
    stats: dict[str, Any] = field(default_factory=dict)
    features: tuple[str, ...] = ANSWER_FEATURES  # those its heads read, in order (older bundles: fewer)
    absent_threshold: float | None = None  # NOT_IN_CATALOG when in_catalog <= this; None: never
    relative_heads: tuple[Head, ...] = ()  # the same claims on ``relative_features`` (older bundles: none)
    relative_features: tuple[str, ...] = ()

    def assess(
        self,
        items: Sequence[RankedItem],
        reranked: bool,
        sibling_similarity: np.ndarray,
        min_confidence: float | None = None,
        siblings: Sequence[str] = (),
        by_words: bool = False,
    ) -> Assessment:
        """The verdict on ``items`` (the whole answer, final order; ``sibling_similarity`` of the
        catalog's references) at ``min_confidence`` (None: the bundle's threshold); ``siblings``:
        the items in contention that share the top item's words; ``by_words``: the top item is told
        by its printed words (``words_settle``)."""
        t = self.threshold if min_confidence is None else min_confidence
        if not items:
            return Assessment(Verdict.NOT_IN_CATALOG, 0.0, (0.0,) * len(self.heads), t, in_catalog=0.0)
        features = np.stack(
            [answer_features(items, h.listed, reranked, sibling_similarity) for h in self.heads]
        )  # (heads, F): each claim's features, read by both sets of heads
        listed = head_probabilities(self.heads, self.features, features)
        if self.relative_heads:
            relative = head_probabilities(self.relative_heads, self.relative_features, features)
            listed = tuple(max(a, b) for a, b in zip(listed, relative, strict=True))
        in_catalog = max(listed)  # each claim (the true item among the first m) says it is here
        answer = Assessment(Verdict.AMBIGUOUS, listed[0], listed, t, in_catalog=in_catalog)
        if listed[0] >= t and words_settle(items, siblings, by_words):
            return replace(answer, verdict=Verdict.IDENTIFIED)
        if listed[0] >= t:  # sure of the look, not of the words: the top item and its siblings
            last = max(
                (n for n, i in enumerate(items[:MAX_LISTED], start=1) if i.item_id in siblings), default=1
            )
            held = [i.item_id for i in items[:last]]
            return replace(answer, ambiguous_item_ids=held, ambiguity=Ambiguity.LABEL)
        for head, p in zip(self.heads[1:], listed[1:], strict=True):
            if p >= t and len(items) >= head.listed:
                listed_items = [i.item_id for i in items[: head.listed]]
                return replace(answer, ambiguous_item_ids=listed_items, ambiguity=Ambiguity.CANDIDATES)
        if self.absent_threshold is not None and in_catalog <= self.absent_threshold:
            return replace(answer, verdict=Verdict.NOT_IN_CATALOG)
        return replace(
            answer, ambiguous_item_ids=[i.item_id for i in items[:MAX_LISTED]], ambiguity=Ambiguity.UNSURE
        )

    def as_dict(self) -> dict[str, Any]:
        """The manifest's ``confidence`` section."""
        relative = None
        if self.relative_heads:
            relative = {
                "features": list(self.relative_features),
                "heads": [h.as_dict() for h in self.relative_heads],
            }
        return {
            "features": list(self.features),
            "threshold": self.threshold,
            "absent_threshold": self.absent_threshold,
            "heads": [h.as_dict() for h in self.heads],
            "relative": relative,
            "stats": self.stats,
        }

    @classmethod
    def from_manifest(cls, section: dict[str, Any] | None) -> Calibrator | None:
        """The manifest's ``confidence`` section; None when the bundle has none (older bundles)."""
        if not section:
            return None
        try:
            features = check_features(section["features"])
            heads = _heads(section["heads"], len(features))
            if not heads:
                raise ValueError("it has no heads")
            relative = section.get("relative")  # older bundles: none
            relative_features = check_features(relative["features"]) if relative else ()
            relative_heads = _heads(relative["heads"], len(relative_features)) if relative else ()
            if relative and len(relative_heads) != len(heads):
                raise ValueError(f"{len(relative_heads)} relative heads for {len(heads)} heads")
            threshold = float(section["threshold"])
            if not 0.0 <= threshold <= UNREACHABLE:
                raise ValueError(f"the threshold {threshold} is not a probability (nor UNREACHABLE)")
            absent = section.get("absent_threshold")  # older bundles: none, so never NOT_IN_CATALOG
            if absent is not None and not 0.0 <= float(absent) <= 1.0:
                raise ValueError(f"the absent threshold {absent} is not a probability")
            return cls(
                heads,
                threshold,
                dict(section.get("stats", {})),
                features,
                None if absent is None else float(absent),
                relative_heads,
                relative_features,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"the bundle's confidence section is not valid: {exc}") from None


def _heads(specs: Sequence[dict[str, Any]], f: int) -> tuple[Head, ...]:
    heads = tuple(Head.from_dict(h, f) for h in specs)
    claims = [h.listed for h in heads]
    if len(heads) > MAX_LISTED or claims != list(range(1, len(heads) + 1)):
        raise ValueError(f"its heads claim {claims} items, not 1, 2, ... (at most {MAX_LISTED})")
    return heads


def _finite(values: Sequence[Any], what: str) -> tuple[float, ...]:
    """``values`` as floats, if every one is a finite number."""
    numbers = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{what} must be finite numbers, got {list(numbers)}")
    return numbers
