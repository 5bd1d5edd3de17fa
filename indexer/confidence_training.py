"""Fitting the answer's calibrator (``roboeye.confidence``) on calibration evidence, at gate training.

Each calibration query gives two answers: its 2D ranking, and its ranking re-ranked
with the chosen K and fusion, so the calibrator holds under every policy (whether
re-ranking ran is one of its features); a multi-view query gives them on its first
views too, under its own id and fold (``query_groups``). A query of an item left out of the catalog
is never right. For each head (the true item among the first m answered items):

- ``logistic``: ``fit_logistic`` on the standardised ``answer_features``;
- ``isotonic``: the same logistic's logit mapped by isotonic regression
  (pool-adjacent-violators), which corrects a logistic that is mis-specified.

The one with the lower out-of-fold Brier score (folds by query, so a query's two
answers fall in the same fold) is refitted on all queries and published. The heads are fitted
twice, on ``config.features`` and on ``config.relative_features`` (``roboeye.confidence``: a
claim's confidence is the more confident of the two). The operating point is the lowest
threshold at which the IDENTIFIED answers reach the target precision, on the out-of-fold
confidences of the answers AUTO gives with the published gate; an answer the words do not settle
(``words_settle``: a sibling of its top item in contention, or its printed words unseen) is
IDENTIFIED at no threshold, as in ``Calibrator.assess``. NOT_IN_CATALOG's operating point
(``absence_point``) is the highest ``in_catalog`` (of the relative heads' claims, where there are
any) at or below which the answers are of items the catalog lacks at ``absent_precision``, weighed
to the expected unknown share, kept where the answers it takes (their best claims of either set,
as ``Calibrator.assess`` applies it) are of unknown items more often than not beyond chance
(``thin_absence_evidence``). Its evidence of absence: the
queries of items left out of the catalog, and every known item's query answered as if its
item had been left out (``leave_item_out``), all out of fold. The heads learn from the latter
only where the calibration queries hold no unknown item (``with_stand_ins``): weighed to the
expected unknown share, they stand in for the unknown items production will send.
Legend: N answers (about 2 per query), F = len(ANSWER_FEATURES).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from indexer.calibration import fit_logistic
from indexer.evaluate import (
    expected_calibration_error,
    known_vs_unknown,
    open_set_figures,
    precision_lower_bound,
)
from indexer.evidence import QueryEvidence, served_answer
from roboeye.catalog import CatalogIndex
from roboeye.confidence import (
    ANSWER_FEATURES,
    CONFIDENCE_BUCKETS,
    MAX_LISTED,
    TOP_SCORE_2D_BUCKETS,
    UNREACHABLE,
    Calibrator,
    ConfidenceConfig,
    Head,
    answer_features,
    check_features,
    cumulative_counts,
    words_settle,
)
from roboeye.identify import IdentifyCatalog, StageOne, siblings_in_contention, top_told_by_words
from roboeye.ranking import Fusion
from roboeye.text import CatalogText

METHODS = ("logistic", "isotonic")
LEFT_OUT_SUFFIX = " (left out)"  # the truth of a known item's query answered with its item left out


@dataclass
class AnswerRows:
    """Every calibration answer's features and labels, per head."""

    features: np.ndarray  # (MAX_LISTED, N, F)
    labels: np.ndarray  # (MAX_LISTED, N) 0/1: the true item is among the first m answered items
    query: np.ndarray  # (N,) index of the answer's query
    auto: np.ndarray  # (N,) bool: the answer AUTO gives with the published gate
    known: np.ndarray  # (N,) bool: the query's item is in the catalog
    # (N,) bool: the words let the answer be IDENTIFIED (``words_settle``); the others never are, at
    # any confidence, so the operating point is placed on the answers the service may identify
    settled: np.ndarray


def answer_rows(
    evidence: Sequence[QueryEvidence],
    index: CatalogIndex,
    pool: int,
    fusion: Fusion,
    fired: Sequence[bool],
    text: CatalogText | None = None,
) -> AnswerRows:
    """The 2D and the re-ranked answer of each query (``fired``: whether AUTO re-ranks it); ``text``:
    the catalog's words where the bundle reads them (``IdentifyCatalog.reads_words``), whose
    siblings in contention the words must settle."""
    item_of_reference, siblings = index.item_of_reference, index.sibling_similarity
    catalog_items = set(item_of_reference.tolist())
    features, labels, query, auto, known, settled = [], [], [], [], [], []
    for n, (ev, fire) in enumerate(zip(evidence, fired, strict=True)):
        answers = [(served_answer(ev, item_of_reference, pool, fusion, False), False)]
        if pool and len(ev.geo):
            answers.append((served_answer(ev, item_of_reference, pool, fusion, True), True))
        for items, reranked in answers:
            ids = [i.item_id for i in items]
            features.append([answer_features(items, m, reranked, siblings) for m in range(1, MAX_LISTED + 1)])
            labels.append([ev.truth in ids[:m] for m in range(1, MAX_LISTED + 1)])
            query.append(n)
            auto.append(reranked == (bool(fire) and len(answers) > 1))
            known.append(ev.truth in catalog_items)
            settled.append(
                words_settle(items, siblings_in_contention(text, items), top_told_by_words(text, items))
            )
    if not features:
        return AnswerRows(
            np.zeros((MAX_LISTED, 0, len(ANSWER_FEATURES))), np.zeros((MAX_LISTED, 0)),
            np.zeros(0, int), np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, bool),
        )  # fmt: skip
    return AnswerRows(
        np.transpose(np.array(features, np.float64), (1, 0, 2)),
        np.array(labels, np.float64).T,
        np.array(query),
        np.array(auto, bool),
        np.array(known, bool),
        np.array(settled, bool),
    )


def isotonic_knots(
    z: np.ndarray, y: np.ndarray, weight: np.ndarray | None = None
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Isotonic regression of 0/1 ``y`` on ``z`` (pool-adjacent-violators), each answer counting
    ``weight`` times (1 without): (block mean z, block mean y). Answers of one z start in one block:
    a tie is one point, whatever the answers' order."""
    order = np.argsort(z, kind="stable")
    w = np.ones(len(z)) if weight is None else np.asarray(weight, np.float64)
    z_sorted, y_sorted, w_sorted = z[order], y[order], w[order]
    starts = np.r_[0, np.nonzero(np.diff(z_sorted))[0] + 1]  # each distinct z's first answer
    tied = np.add.reduceat(np.c_[w_sorted * z_sorted, w_sorted * y_sorted, w_sorted], starts).tolist()
    blocks: list[list[float]] = []  # [sum w z, sum w y, sum w]
    for block in tied:
        blocks.append(block)
        while len(blocks) > 1 and blocks[-2][1] / blocks[-2][2] >= blocks[-1][1] / blocks[-1][2]:
            last = blocks.pop()
            blocks[-1] = [a + b for a, b in zip(blocks[-1], last, strict=True)]
    return tuple(b[0] / b[2] for b in blocks), tuple(b[1] / b[2] for b in blocks)


def fit_head(
    x: np.ndarray, y: np.ndarray, listed: int, method: str, weight: np.ndarray | None = None
) -> Head:
    """One head on (N, F) features and (N,) 0/1 labels, each answer counting ``weight`` times."""
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale < 1e-9] = 1.0  # a constant feature (e.g. never re-ranked) carries no weight
    coefficients = fit_logistic((x - mean) / scale, y, sample_weight=weight)
    head = Head(listed, tuple(mean.tolist()), tuple(scale.tolist()), tuple(coefficients.tolist()))
    if method == "isotonic":
        knots = isotonic_knots(head.logits(x), y, weight)
        head = Head(listed, head.mean, head.scale, head.coefficients, knots)
    return head


def query_groups(evidence: Sequence[QueryEvidence]) -> np.ndarray:
    """(E,) each evidence's query as a dense index over distinct query ids: a query's answers on its
    first views (``indexer.gate_train.view_prefixes``) share its id, so they share its fold."""
    ids: dict[str, int] = {}
    return np.array([ids.setdefault(ev.query.query_id, len(ids)) for ev in evidence], int)


def out_of_fold(
    x: np.ndarray,
    y: np.ndarray,
    query: np.ndarray,
    listed: int,
    method: str,
    folds: int,
    seed: int,
    extra: tuple[np.ndarray, np.ndarray] | None = None,
    weight: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) probabilities of each answer from a head fitted on the other folds' queries (each answer
    counting ``weight`` times), and those of the ``extra`` answers (features, query index: each
    predicted by the head its query's fold held out), which the heads do not learn from."""
    queries = np.random.default_rng(seed).permutation(int(query.max()) + 1)
    extra_x, extra_query = extra if extra is not None else (np.zeros((0, x.shape[1])), np.zeros(0, int))
    probabilities, extra_probabilities = np.zeros(len(y)), np.zeros(len(extra_query))
    for held in np.array_split(queries, folds):
        test, extra_test = np.isin(query, held), np.isin(extra_query, held)
        head = fit_head(x[~test], y[~test], listed, method, None if weight is None else weight[~test])
        probabilities[test] = head.probabilities(x[test])
        if extra_test.any():
            extra_probabilities[extra_test] = head.probabilities(extra_x[extra_test])
    return probabilities, extra_probabilities


def leave_item_out(ev: QueryEvidence, item_of_reference: np.ndarray) -> QueryEvidence:
    """``ev`` as if its item were not in the catalog: that item's references gone from the 2D
    ranking with their geometric scores, the rest as it was. Its truth is then an unknown item (one
    the catalog lacks, with its siblings still in it: the new flavour of a known brand)."""
    keep = item_of_reference[ev.ref_ids] != ev.truth
    stage = StageOne(
        ev.stage.embedding,
        ev.ref_scores[keep],
        ev.ref_ids[keep],
        [i for i in ev.stage.items if i.item_id != ev.truth],
    )
    query = replace(ev.query, item_id=f"{ev.truth}{LEFT_OUT_SUFFIX}")
    return replace(ev, query=query, stage=stage, geo=ev.geo[keep[: len(ev.geo)]], _text_by_pool={})


def left_out_rows(
    evidence: Sequence[QueryEvidence],
    index: CatalogIndex,
    pool: int,
    fusion: Fusion,
    fired: Sequence[bool],
    text: CatalogText | None = None,
) -> tuple[AnswerRows, np.ndarray]:
    """The answers of every known item's query with its item left out (``leave_item_out``), and
    the index in ``evidence`` of each answer's query. The pool is cut to the geometric scores
    left where the item's references took some of them. A query whose references are all of its item
    (the catalog's only one) has no answer left: one of no item is NOT_IN_CATALOG whatever the heads
    say (``Calibrator.assess``), so it shows nothing of how an unknown item's photo is answered."""
    item_of_reference = index.item_of_reference
    catalog_items = set(item_of_reference.tolist())
    known, left_out = [], []
    for n, ev in enumerate(evidence):
        left = leave_item_out(ev, item_of_reference) if ev.truth in catalog_items else None
        if left is not None and len(left.ref_ids):
            known.append(n)
            left_out.append(left)
    depth = min((len(ev.geo) for ev in left_out if len(ev.geo)), default=pool)
    rows = answer_rows(left_out, index, min(pool, depth), fusion, [fired[n] for n in known], text)
    return rows, np.asarray(known, int)[rows.query]


def with_stand_ins(
    rows: AnswerRows, left: AnswerRows, left_query: np.ndarray, share: float
) -> tuple[AnswerRows, np.ndarray, np.ndarray]:
    """``rows`` and, standing in for the unknown items a calibration without any lacks, every left-out
    answer, weighed so that they make ``share`` of the queries; (N,) bool marking the stand-ins, and
    (N,) the answers' weights (1 for the calibration's own). A head fitted on known items alone rates
    a new item's photo as sure as a known one's (it has seen no wrong answer like it); the stand-ins
    make it pay for them at production's mix."""
    own_queries, left_queries = len(np.unique(rows.query)), len(np.unique(left_query))
    stand_in_weight = share / (1.0 - share) * own_queries / left_queries
    joined = AnswerRows(
        np.concatenate([rows.features, left.features], axis=1),
        np.concatenate([rows.labels, left.labels], axis=1),
        np.r_[rows.query, left_query],
        np.r_[rows.auto, left.auto],
        np.r_[rows.known, np.zeros(len(left_query), bool)],
        np.r_[rows.settled, left.settled],
    )
    stand_in = np.r_[np.zeros(len(rows.query), bool), np.ones(len(left_query), bool)]
    return joined, stand_in, np.where(stand_in, stand_in_weight, 1.0)


def operating_point(
    p: np.ndarray,
    correct: np.ndarray,
    target: float,
    weight: np.ndarray | None = None,
    eligible: np.ndarray | None = None,
) -> tuple[float, dict[str, Any]]:
    """The lowest threshold, ``target`` or above, whose answers (p >= threshold, and ``eligible``:
    those the verdict may identify) reach ``target`` precision (each answer counting ``weight``
    times), and its figures; UNREACHABLE (nothing IDENTIFIED) when no threshold does.

    Not below ``target``: the precision of answers down to a lower threshold is paid for by the
    confident ones, and holds only for the calibration queries' mix. A production with more items
    the catalog lacks (say, a catalog that fell behind) would get more wrong IDENTIFIED answers;
    answers each calibrated to ``target`` keep it whatever the mix.
    """
    if eligible is not None:  # below any threshold: identified at none, still in the coverage's count
        p = np.where(eligible, p, -1.0)
    order = np.argsort(-p, kind="stable")
    w = np.ones(len(p)) if weight is None else np.asarray(weight, np.float64)[order]
    p_sorted, hits, counted = p[order], np.cumsum(w * correct[order]), np.cumsum(w)
    last = np.r_[np.nonzero(np.diff(p_sorted))[0], len(p) - 1]  # the last answer of each distinct p
    precision = hits[last] / counted[last]
    meets = np.nonzero((precision >= target) & (p_sorted[last] >= target))[0]
    if not len(meets):
        return UNREACHABLE, {"precision": None, "precision_lower_95": None, "coverage": 0.0, "identified": 0}
    best = int(last[meets[-1]])
    reached = float(hits[best] / counted[best])
    stats = {
        "precision": reached,
        # the Wilson bound of the (weighed) precision over the answers' count
        "precision_lower_95": precision_lower_bound(round(reached * (best + 1)), best + 1),
        "coverage": float(counted[best] / counted[-1]),
        "identified": best + 1,
    }
    return float(p_sorted[best]), stats


# NOT_IN_CATALOG's threshold needs out-of-fold answers that are of unknown items more often than not
# beyond chance (their precision's 95% lower bound above this): one or two answers show nothing.
MIN_ABSENT_LOWER_BOUND = 0.5


def absence_point(
    in_catalog: np.ndarray, known: np.ndarray, target: float, expected_unknown_share: float
) -> tuple[float | None, dict[str, Any]]:
    """The highest threshold whose answers (in_catalog <= threshold) are of unknown items at
    ``target`` precision, and its figures (``absence_figures``); None (never NOT_IN_CATALOG) when
    no threshold is.

    The precision is weighed to ``expected_unknown_share``: each unknown answer counts share /
    calibration's share, each known one (1 - share) / (1 - calibration's share), so a calibration
    set richer in unknown items than production does not buy NOT_IN_CATALOG answers that
    production would find wrong.
    """
    stats = absence_figures(in_catalog, known, None, target, expected_unknown_share)
    unknown = ~known
    if not unknown.any():
        return None, stats | {"why": "no calibration answer of an item left out of the catalog"}
    weight_unknown, weight_known = _absence_weights(known, expected_unknown_share)
    order = np.argsort(in_catalog, kind="stable")
    p_sorted = in_catalog[order]
    unknown_below = np.cumsum(unknown[order])
    known_below = np.cumsum(known[order])
    last = np.r_[np.nonzero(np.diff(p_sorted))[0], len(p_sorted) - 1]  # the last answer of each distinct p
    weighted_unknown = weight_unknown * unknown_below[last]
    precision = weighted_unknown / (weighted_unknown + weight_known * known_below[last])
    meets = np.nonzero(precision >= target)[0]
    if not len(meets):
        return None, stats | {"why": f"no threshold reaches precision {target}"}
    threshold = float(p_sorted[int(last[meets[-1]])])
    return threshold, absence_figures(in_catalog, known, threshold, target, expected_unknown_share)


def thin_absence_evidence(figures: dict[str, Any]) -> str:
    """Why NOT_IN_CATALOG's threshold with these figures (``absence_figures``) rests on too few
    answers to keep; "" where its precision's lower bound is above MIN_ABSENT_LOWER_BOUND."""
    bound, answers = figures["precision_lower_95"], figures["not_in_catalog"]
    if bound is not None and bound > MIN_ABSENT_LOWER_BOUND:
        return ""
    shown = "no answer" if bound is None else f"{answers} answer{'s' * (answers != 1)}"
    return (
        f"its best threshold takes {shown} out of fold, too few to show that they are of unknown "
        f"items more often than not (95% lower bound {'-' if bound is None else f'{bound:.3f}'})"
    )


def _absence_weights(known: np.ndarray, expected_unknown_share: float) -> tuple[float, float]:
    """What an unknown and a known answer each weigh in NOT_IN_CATALOG's precision (``absence_point``)."""
    calibration_share = float((~known).mean()) if len(known) else 0.0
    share = expected_unknown_share
    weight_unknown = share / calibration_share if calibration_share > 0.0 else 0.0
    weight_known = (1.0 - share) / (1.0 - calibration_share) if calibration_share < 1.0 else 0.0
    return weight_unknown, weight_known


def absence_figures(
    in_catalog: np.ndarray,
    known: np.ndarray,
    threshold: float | None,
    target: float,
    expected_unknown_share: float,
) -> dict[str, Any]:
    """NOT_IN_CATALOG's figures on these answers at ``threshold`` (None: never): its precision
    weighed as ``absence_point`` weighs it, the Wilson bound, the answers, and the shares of the
    unknown and the known answers it takes."""
    unknown = ~known
    stats: dict[str, Any] = {
        "target_precision": target,
        "calibration_unknown_share": float(unknown.mean()) if len(known) else 0.0,
        "expected_unknown_share": expected_unknown_share,
        "precision": None,
        "precision_lower_95": None,
        "not_in_catalog": 0,
        "unknown_answered": 0.0,
        "known_answered": 0.0,
    }
    answered = in_catalog <= threshold if threshold is not None else np.zeros(len(known), bool)
    answers, hits = int(answered.sum()), int((answered & unknown).sum())
    if not answers:
        return stats
    weight_unknown, weight_known = _absence_weights(known, expected_unknown_share)
    weighted = weight_unknown * hits / (weight_unknown * hits + weight_known * (answers - hits))
    return stats | {
        "precision": float(weighted),
        # the Wilson bound of the weighted precision over the answers' count
        "precision_lower_95": precision_lower_bound(round(weighted * answers), answers),
        "not_in_catalog": answers,
        "unknown_answered": hits / max(int(unknown.sum()), 1),
        "known_answered": (answers - hits) / max(int(known.sum()), 1),
    }


def calibration_answers(
    features: np.ndarray, confidence: np.ndarray, identified_share: float
) -> dict[str, Any]:
    """What calibration's AUTO answers looked like, for the drift alert and its dashboard: their
    IDENTIFIED share and the cumulative counts of their top 2D score and (out-of-fold) confidence
    in the embed-gate histograms' buckets. ``features``: (N, F) head 1's."""
    top_2d = features[:, ANSWER_FEATURES.index("score_2d")]
    return {
        "count": len(confidence),
        "identified_share": identified_share,
        "top_score_2d": {
            "le": list(TOP_SCORE_2D_BUCKETS),
            "cumulative": cumulative_counts(top_2d, TOP_SCORE_2D_BUCKETS),
        },
        "confidence": {
            "le": list(CONFIDENCE_BUCKETS),
            "cumulative": cumulative_counts(confidence, CONFIDENCE_BUCKETS),
        },
    }


@dataclass
class FittedHeads:
    """One head per claim (the true item among the first m), fitted on some of the features, with
    its out-of-fold probabilities of the calibration answers and of the left-out ones."""

    heads: list[Head]
    stats: list[dict[str, Any]]
    oof: list[np.ndarray]  # per head, (N,)
    oof_left: list[np.ndarray]  # per head, the left-out answers'


def fit_heads(
    rows: AnswerRows,
    left: AnswerRows,
    group: np.ndarray,
    left_query: np.ndarray,
    features: Sequence[str],
    config: ConfidenceConfig,
    weight: np.ndarray,
) -> FittedHeads | str:
    """The heads on ``features``, each logistic or isotonic by the lower out-of-fold Brier score (each
    answer counting ``weight`` times); why not, when an answer set has one class only."""
    columns = [ANSWER_FEATURES.index(name) for name in features]
    fitted = FittedHeads([], [], [], [])
    for m in range(MAX_LISTED):
        x, y = rows.features[m][:, columns], rows.labels[m]
        if y.min() == y.max():
            more = "of items left out of the catalog" if y[0] else "of the catalog's items"
            return (
                f"every calibration answer is {'right' if y[0] else 'wrong'} for the first {m + 1} "
                f"item(s): nothing to calibrate (add queries {more})"
            )
        scores = {}
        extra = (left.features[m][:, columns], group[left_query])
        for method in METHODS:
            p, p_left = out_of_fold(
                x, y, group[rows.query], m + 1, method, config.folds, config.seed, extra, weight
            )
            brier = float(np.average((p - y) ** 2, weights=weight))
            scores[method] = (p, brier, expected_calibration_error(p, y), p_left)
        method = min(METHODS, key=lambda name: scores[name][1])
        fitted.heads.append(fit_head(x, y, m + 1, method, weight))
        fitted.oof.append(scores[method][0])
        fitted.oof_left.append(scores[method][3])
        fitted.stats.append(
            {"listed": m + 1, "method": method}
            | {f"{name}_brier": s[1] for name, s in scores.items()}
            | {f"{name}_ece": s[2] for name, s in scores.items()}
        )
    return fitted


def fit_calibrator(
    evidence: Sequence[QueryEvidence],
    index: CatalogIndex,
    pool: int,
    fusion: Fusion,
    fired: Sequence[bool],
    config: ConfidenceConfig | None = None,
    text: CatalogText | None = None,
) -> tuple[Calibrator | None, str]:
    """(the calibrator, "") or (None, why not); ``text``: the catalog's words where the bundle reads
    them, for the verdict's word rule (``words_settle``)."""
    config = config or ConfidenceConfig()  # its ranges checked as it was made
    share = config.expected_unknown_share
    features = check_features(config.features)
    relative_features = (
        () if config.relative_features in ((), features) else check_features(config.relative_features)
    )
    group = query_groups(evidence)
    queries = int(group.max()) + 1 if len(group) else 0
    needed = max(config.min_queries, config.folds)  # every fold holds out a query
    if queries < needed:
        return None, f"{queries} calibration queries, at least {needed} are needed"
    rows = answer_rows(evidence, index, pool, fusion, fired, text)
    left, left_query = left_out_rows(evidence, index, pool, fusion, fired, text)
    stand_in, weight = np.zeros(len(rows.query), bool), np.ones(len(rows.query))
    if rows.known.all() and len(left_query):  # no unknown item among the calibration queries
        rows, stand_in, weight = with_stand_ins(rows, left, left_query, share)
    fitted = fit_heads(rows, left, group, left_query, features, config, weight)
    if isinstance(fitted, str):
        return None, fitted
    relative = (
        fit_heads(rows, left, group, left_query, relative_features, config, weight)
        if relative_features
        else None
    )
    if isinstance(relative, str):
        return None, relative
    auto = rows.auto
    # a claim's confidence: the more confident heads; the evidence of absence: the relative ones'
    oof = (
        [np.maximum(a, b) for a, b in zip(fitted.oof, relative.oof, strict=True)] if relative else fitted.oof
    )
    oof_left = (
        [np.maximum(a, b) for a, b in zip(fitted.oof_left, relative.oof_left, strict=True)]
        if relative
        else fitted.oof_left
    )
    correct = rows.labels[0][auto]
    threshold, point = operating_point(
        oof[0][auto], correct, config.target_precision, weight[auto], rows.settled[auto]
    )
    own = auto & ~stand_in  # the calibration queries' own answers (the stand-ins are among the left-out)
    known = rows.known[own]

    def best_claim(own_oof: list[np.ndarray], left_oof: list[np.ndarray]) -> np.ndarray:
        """The answers' most confident claims (their ``in_catalog`` under those heads): the calibration
        queries' own, then every known item's answered as if it were left out."""
        left_best = np.max([p[left.auto] for p in left_oof], axis=0) if len(left.query) else np.zeros(0)
        return np.r_[np.max([p[own] for p in own_oof], axis=0), left_best]

    # NOT_IN_CATALOG's evidence: the unknown items' answers and the left-out ones. Its threshold is
    # placed on the relative heads' claims, which a new camera does not lower; the answers'
    # in_catalog, by which it is applied, is their best claim of either set (``Calibrator.assess``)
    in_catalog = best_claim(oof, oof_left)
    absent_known = np.r_[known, np.zeros(len(in_catalog) - len(known), bool)]
    absent_threshold, absent = absence_point(
        best_claim(relative.oof, relative.oof_left) if relative else in_catalog,
        absent_known,
        config.absent_precision,
        share,
    )
    if relative and absent_threshold is not None:
        absent |= absence_figures(in_catalog, absent_known, absent_threshold, config.absent_precision, share)
    why = thin_absence_evidence(absent) if absent_threshold is not None else ""
    if why:
        absent_threshold = None
        never = absence_figures(in_catalog, absent_known, None, config.absent_precision, share)
        absent = never | {"why": why}
    absent["left_out_answers"] = len(absent_known) - len(known)
    stats = {
        "queries": queries,
        "unknown_queries": len(set(group[rows.query[own]][~known].tolist())),
        # known items' queries answered as if left out that the heads learned from, for want of unknown
        # ones, and the weight of each of their answers (theirs: share / (1 - share) of the queries)
        "stand_in_unknown_queries": len(set(group[rows.query[stand_in]].tolist())),
        "stand_in_weight": float(weight[stand_in][0]) if stand_in.any() else 0.0,
        "target_precision": config.target_precision,
        "operating_point": {"on": f"out-of-fold ({config.folds} folds), AUTO answers", **point},
        "absence_point": absent,
        # the calibration's own answers, as live ones will be compared with them
        "answers": calibration_answers(
            rows.features[0][own],
            oof[0][own],
            float(np.mean((oof[0][own] >= threshold) & rows.settled[own])),
        ),
        "ece_auto": expected_calibration_error(oof[0][own], rows.labels[0][own]),
        **known_vs_unknown(in_catalog[: len(known)], known, [evidence[q].truth for q in rows.query[own]]),
        "heads": fitted.stats,
        "relative_heads": relative.stats if relative else [],
    }
    calibrator = Calibrator(
        tuple(fitted.heads),
        threshold,
        stats,
        features,
        absent_threshold,
        tuple(relative.heads) if relative else (),
        relative_features,
    )
    return calibrator, ""


def evidence_open_set_figures(
    catalog: IdentifyCatalog, evidence: Sequence[QueryEvidence], fired: Sequence[bool]
) -> dict[str, Any] | None:
    """``open_set_figures`` of the answers the bundle gives (re-ranked where ``fired``), assessed by its
    calibrator as serving does; None when the bundle has no calibrator."""
    if catalog.calibrator is None:
        return None
    item_of_reference = catalog.index.item_of_reference
    catalog_items = set(item_of_reference.tolist())
    assessments, correct = [], []
    for ev, fire in zip(evidence, fired, strict=True):
        reranked = bool(fire) and len(ev.geo) > 0
        answer = served_answer(ev, item_of_reference, catalog.pool_size, catalog.fusion, reranked)
        assessments.append(catalog.assess(answer, reranked))
        correct.append(answer[0].item_id == ev.truth if answer else False)
    return open_set_figures(
        [a.verdict for a in assessments],
        [a.ambiguity for a in assessments],
        [a.confidence for a in assessments],
        [a.in_catalog for a in assessments],
        correct,
        [ev.truth in catalog_items for ev in evidence],
        [ev.truth for ev in evidence],
    )
