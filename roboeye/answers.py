"""What Identify takes and answers, and stage two's scores, as the domain sees it (no model code:
clients import this alone)."""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from roboeye.text import TextMatch, Word


class RerankPolicy(enum.Enum):
    AUTO = "auto"
    ALWAYS = "always"
    NEVER = "never"


MAX_ITEM_ID_CHARS = 256  # an item id in a request (candidates, feedback)

class Verdict(enum.Enum):
    """What a robot may do with the answer (``roboeye.confidence`` gives it)."""

    UNSPECIFIED = "unspecified"  # the bundle has no calibrator: only the ranking
    IDENTIFIED = "identified"  # the top item, with at least the minimum confidence
    AMBIGUOUS = "ambiguous"  # most likely one of the listed items (2 or more); not sure which
    NOT_IN_CATALOG = "not_in_catalog"  # on evidence of absence (``roboeye.confidence``)


class Ambiguity(enum.Enum):
    """Why an answer is AMBIGUOUS, so that the cell knows what its next look should show."""

    UNSPECIFIED = "unspecified"  # not AMBIGUOUS, or a server from before the field
    # sure of the look, not of the printed words that tell the top item from its siblings: show its label
    LABEL = "label"
    CANDIDATES = "candidates"  # the item is one of the listed ones, at the confidence; not which
    UNSURE = "unsure"  # no item nor set of them reaches the confidence, and nothing says it is absent


@dataclass
class IdentifyRequest:
    views: list[bytes]
    candidate_item_ids: list[str] = field(default_factory=list)
    top_k: int = 0
    policy: RerankPolicy = RerankPolicy.AUTO
    deadline: float | None = None  # time.monotonic() value by which the answer is due
    min_confidence: float | None = None  # the verdict's operating point; None = the bundle's


@dataclass
class Match:
    item_id: str
    score: float
    score_2d: float
    geometric_score: float | None
    rank_2d: int  # 1-based
    reference_id: str
    text_score: float | None = None  # its text evidence in [-1, 1] where the words were read
    matched_words: list[str] = field(default_factory=list)  # its own words the views showed
    contradicting_words: list[str] = field(default_factory=list)  # a sibling's words it lacks, shown


def describe_words(matched: Sequence[str], contradicting: Sequence[str]) -> str:
    """The words read that speak for an item (``+``) and against it (``-``, a sibling's)."""
    return " ".join([f"+{w}" for w in matched] + [f"-{w}" for w in contradicting])


@dataclass
class StageTimings:
    decode_seconds: float = 0.0
    embed_seconds: float = 0.0
    search_seconds: float = 0.0
    gate_seconds: float = 0.0
    rerank_seconds: float = 0.0
    total_seconds: float = 0.0


@dataclass
class Identification:
    matches: list[Match]
    reranked: bool
    gate_probability: float | None
    degraded: bool
    degraded_reason: str
    catalog_version: str
    timings: StageTimings
    embedding: np.ndarray  # (D,) the fused query embedding the gate saw
    ranking_2d: list[str]  # every searched item in stage-one order
    scores_2d: list[float]  # their stage-one scores
    pool_items: int = 0  # how many of ranking_2d the K re-ranked references cover (0 = unknown)
    references_verified: int = 0  # pool references stage two scored (0: it gave no scores)
    verdict: Verdict = Verdict.UNSPECIFIED
    confidence: float | None = None  # calibrated P(the top item is the true one); None without a calibrator
    confidence_threshold: float | None = None  # the minimum confidence the verdict was given at
    ambiguous_item_ids: list[str] = field(default_factory=list)  # AMBIGUOUS: the items too close to call
    ambiguity: Ambiguity = Ambiguity.UNSPECIFIED  # AMBIGUOUS: why
    in_catalog_confidence: float | None = None  # P(the catalog holds the item); not sent
    # AMBIGUOUS on fewer views than the service takes: send this call's views again with another
    another_view_may_settle: bool = False


@dataclass
class StageTwoScores:
    """Stage two's evidence on one query and K references."""

    geometric: np.ndarray  # (K,) float32 in [0, 1], one per reference, mean over the views
    text: dict[str, TextMatch] | None = None  # per distinct item of the references; None: words not read
    words: list[Word] | None = None  # what was read on the views (None: not read)
    prepare_seconds: float = 0.0  # the views' geometric preparation
    pair_seconds: float = 0.0  # all K pairs' geometric scores
    read_seconds: float = 0.0  # reading the views' words
