"""The answer's calibrator and verdict (roboeye/confidence.py), its fitting, and the open-set figures."""

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from indexer.calibration import fit_logistic
from indexer.confidence_training import (
    LEFT_OUT_SUFFIX,
    absence_figures,
    absence_point,
    answer_rows,
    fit_calibrator,
    isotonic_knots,
    leave_item_out,
    left_out_rows,
    operating_point,
    out_of_fold,
    query_groups,
    thin_absence_evidence,
)
from indexer.csv_files import LabelledQuery
from indexer.evaluate import (
    answers_to_show,
    auroc,
    auroc_interval,
    calibrated_ece,
    expected_calibration_error,
    open_set_figures,
    precision_lower_bound,
    risk_coverage,
)
from indexer.evidence import QueryEvidence
from indexer.gate_train import view_prefixes
from roboeye.answers import Ambiguity, Verdict
from roboeye.catalog import CatalogIndex, build_flat_index
from roboeye.confidence import (
    ANSWER_FEATURES,
    MAX_LISTED,
    RELATIVE_FEATURES,
    UNREACHABLE,
    Calibrator,
    ConfidenceConfig,
    Head,
    answer_features,
)
from roboeye.errors import BundleError
from roboeye.identify import StageOne
from roboeye.ranking import Fusion, RankedItem, rank_items
from roboeye.text import TextMatch

ITEMS = np.array([f"item-{i}" for i in range(12)])  # reference r shows item r
INDEX = CatalogIndex(build_flat_index(np.eye(len(ITEMS), dtype=np.float32)), ITEMS.tolist())
SIBLINGS = INDEX.sibling_similarity  # one view an item: 0


def _evidence(truth: str, scores: list[float], geo: list[float], query_id: str = "") -> QueryEvidence:
    order = np.argsort(scores)[::-1]
    stage = StageOne(np.zeros(4, np.float32), np.array(scores, np.float32)[order], order.astype(np.int64), [])
    geo_sorted = np.array(geo, np.float32)[order][:8]
    query = LabelledQuery(query_id or f"q-{truth}", truth)
    return QueryEvidence(query, stage, geo_sorted, None, None, 0, 0, 0, 0, 0)


def synthetic_evidence(seed: int = 0, known: int = 80, unknown: int = 30) -> list[QueryEvidence]:
    """Known queries: the true item leads in 2D (a quarter of them barely, behind or beside a look-alike)
    and geometrically; unknown items' queries: low, flat scores and no geometric support."""
    rng = np.random.default_rng(seed)
    evidence = []
    for n in range(known):
        t = n % len(ITEMS)
        scores = rng.uniform(0.2, 0.4, len(ITEMS))
        geo = rng.uniform(0.0, 0.1, len(ITEMS))
        hard = n % 4 == 0
        scores[t] = rng.uniform(0.45, 0.55) if hard else rng.uniform(0.6, 0.9)
        geo[t] = rng.uniform(0.2, 0.5) if hard else rng.uniform(0.6, 1.0)
        if hard:  # a look-alike beside it
            other = (t + 1) % len(ITEMS)
            scores[other], geo[other] = scores[t] + rng.uniform(-0.03, 0.03), geo[t] + rng.uniform(-0.1, 0.1)
        evidence.append(_evidence(str(ITEMS[t]), scores.tolist(), geo.tolist(), f"known-{n}"))
    for n in range(unknown):
        scores = rng.uniform(0.2, 0.42, len(ITEMS))
        geo = rng.uniform(0.0, 0.15, len(ITEMS))
        evidence.append(_evidence(f"new-{n}", scores.tolist(), geo.tolist(), f"unknown-{n}"))
    return evidence


def _assessments(calibrator: Calibrator, evidence, reranked=True):
    fusion = Fusion("linear", weight=0.5)
    out = []
    for ev in evidence:
        items = rank_items(ev.ref_scores, ev.ref_ids, ITEMS, ev.geo if reranked else None, fusion)
        out.append((items, calibrator.assess(items, reranked, SIBLINGS)))
    return out


@pytest.fixture(scope="module")
def fitted() -> Calibrator:
    evidence = synthetic_evidence()
    calibrator, why = fit_calibrator(evidence, INDEX, 8, Fusion("linear", weight=0.5), [True] * len(evidence))
    assert why == "" and calibrator is not None
    return calibrator


def test_fitted_calibrator_identifies_known_and_refuses_unknown_items(fitted):
    assert len(fitted.heads) == MAX_LISTED and 0.0 < fitted.threshold <= 1.0
    point = fitted.stats["operating_point"]
    assert point["precision"] >= 0.99 and point["coverage"] > 0.3
    assert fitted.stats["unknown_queries"] == 30
    assert fitted.stats["auroc_known_vs_unknown"] > 0.9
    low, high = fitted.stats["auroc_interval_90"]
    assert low <= fitted.stats["auroc_known_vs_unknown"] <= high
    for head in fitted.stats["heads"]:
        assert head["method"] in ("logistic", "isotonic")
        assert head[f"{head['method']}_brier"] == min(head["logistic_brier"], head["isotonic_brier"])
    fresh = synthetic_evidence(seed=1)  # other draws of the same world
    results = _assessments(fitted, fresh)
    identified = [(items, a) for items, a in results if a.verdict is Verdict.IDENTIFIED]
    correct = [
        items[0].item_id == ev.truth
        for ev, (items, a) in zip(fresh, results, strict=True)
        if a.verdict is Verdict.IDENTIFIED
    ]
    assert len(identified) > 20 and np.mean(correct) >= 0.95
    unknown = [a for ev, (_, a) in zip(fresh, results, strict=True) if ev.truth.startswith("new-")]
    assert np.mean([a.verdict is Verdict.NOT_IN_CATALOG for a in unknown]) > 0.9
    known = [a for ev, (_, a) in zip(fresh, results, strict=True) if not ev.truth.startswith("new-")]
    assert np.mean([a.verdict is Verdict.NOT_IN_CATALOG for a in known]) <= 0.05
    absent = fitted.stats["absence_point"]
    assert fitted.absent_threshold is not None and absent["precision"] >= 0.95
    assert Calibrator.from_manifest(fitted.as_dict()).absent_threshold == fitted.absent_threshold


def test_a_camera_that_lowers_every_2d_score_sends_known_items_to_not_in_catalog_without_relative_heads():
    evidence = synthetic_evidence()
    fusion = Fusion("linear", weight=0.5)
    known = [ev for ev in synthetic_evidence(seed=1) if not ev.truth.startswith("new")]
    dimmer = [replace(ev, stage=replace(ev.stage, ref_scores=ev.stage.ref_scores * 0.8)) for ev in known]
    configs = {
        "all": ConfidenceConfig(relative_features=()),
        "relative": ConfidenceConfig(features=RELATIVE_FEATURES, relative_features=()),
        "both": ConfidenceConfig(),  # the default
    }
    absent, identified = {}, {}
    for name, config in configs.items():
        calibrator, why = fit_calibrator(evidence, INDEX, 8, fusion, [True] * len(evidence), config)
        assert why == "" and calibrator.features == config.features
        assert bool(calibrator.relative_heads) == (name == "both")
        results = _assessments(calibrator, dimmer)
        absent[name] = np.mean([a.verdict is Verdict.NOT_IN_CATALOG for _, a in results])
        hits = [items[0].item_id == ev.truth for (items, a), ev in zip(results, dimmer, strict=True)
                if a.verdict is Verdict.IDENTIFIED]  # fmt: skip
        assert all(hits)
        identified[name] = len(hits)
    assert "score_2d" not in RELATIVE_FEATURES and "over_siblings_2d" not in RELATIVE_FEATURES
    # measured 0.025, 0.025, 0.175
    assert max(absent["both"], absent["relative"]) <= 0.05 < 0.1 <= absent["all"]
    assert identified["both"] > identified["all"]  # measured 55 against 32
    with pytest.raises(ValueError, match="not distinct ones of"):
        fit_calibrator(evidence, INDEX, 8, fusion, [True] * len(evidence), ConfidenceConfig(features=("x",)))


def test_both_sets_of_heads_answer_the_more_confident_and_neither_says_absent_where_the_other_vouches(fitted):
    assert fitted.relative_features == RELATIVE_FEATURES and len(fitted.relative_heads) == MAX_LISTED
    assert fitted.stats["relative_heads"] and len(fitted.stats["relative_heads"]) == MAX_LISTED
    items = _items("a", "b", "c", "d")
    sure, unsure = (_constant_head(m, 0.995) for m in (1, 2, 3)), (_constant_head(m, 0.1) for m in (1, 2, 3))
    relative = tuple(_constant_head(m, 0.3, len(RELATIVE_FEATURES)) for m in (1, 2, 3))
    sharp = Calibrator(tuple(sure), 0.99, {}, ANSWER_FEATURES, 0.5, relative, RELATIVE_FEATURES)
    answer = sharp.assess(items, False, SIBLINGS)
    assert answer.verdict is Verdict.IDENTIFIED and answer.confidence == pytest.approx(0.995)
    assert answer.in_catalog == pytest.approx(0.995)  # its most confident claim, of either set
    cautious = replace(sharp, heads=tuple(unsure))  # a new camera: the absolute scores fell
    answer = cautious.assess(items, False, SIBLINGS)
    assert answer.listed_confidences == pytest.approx((0.3, 0.3, 0.3))
    assert answer.in_catalog == pytest.approx(0.3)
    assert answer.verdict is Verdict.NOT_IN_CATALOG  # the relative heads are sure enough of absence
    held = replace(
        cautious, relative_heads=tuple(_constant_head(m, 0.6, len(RELATIVE_FEATURES)) for m in (1, 2, 3))
    )
    assert (
        held.assess(items, False, SIBLINGS).verdict is Verdict.AMBIGUOUS
    )  # not "not ours" on the cautious heads' say
    # the relative heads would say absent, but the absolute ones vouch for the answer at 0.7: an
    # answer likely right is of an item the catalog holds
    vouched = replace(cautious, heads=tuple(_constant_head(m, 0.7) for m in (1, 2, 3)))
    answer = vouched.assess(items, False, SIBLINGS)
    assert answer.verdict is Verdict.AMBIGUOUS and answer.in_catalog == pytest.approx(0.7)
    restored = Calibrator.from_manifest(sharp.as_dict())
    assert restored.relative_heads == sharp.relative_heads and restored.relative_features == RELATIVE_FEATURES
    with pytest.raises(BundleError, match="relative heads"):
        Calibrator.from_manifest(
            {**sharp.as_dict(), "relative": {"features": list(RELATIVE_FEATURES), "heads": []}}
        )


def test_min_confidence_moves_the_operating_point(fitted):
    items, _ = _assessments(fitted, synthetic_evidence(seed=2, known=1, unknown=0))[0]
    assert fitted.assess(items, True, SIBLINGS, min_confidence=0.0).verdict is Verdict.IDENTIFIED
    strict = fitted.assess(items, True, SIBLINGS, min_confidence=1.0)
    assert strict.threshold == 1.0
    assert (strict.verdict is Verdict.IDENTIFIED) == (strict.confidence >= 1.0)


def _constant_head(listed: int, probability: float, f: int = len(ANSWER_FEATURES)) -> Head:
    logit = math.log(probability / (1 - probability))
    return Head(listed, (0.0,) * f, (1.0,) * f, (0.0,) * f + (logit,))


def _items(*ids: str) -> list[RankedItem]:
    return [RankedItem(i, 1.0 - n / 10, 1.0 - n / 10, None, n + 1, n) for n, i in enumerate(ids)]


def test_verdict_rule_ambiguous_lists_the_smallest_confident_set():
    calibrator = Calibrator((_constant_head(1, 0.6), _constant_head(2, 0.9), _constant_head(3, 0.995)), 0.99)
    answer = calibrator.assess(_items("a", "b", "c", "d"), False, SIBLINGS)
    assert answer.verdict is Verdict.AMBIGUOUS and answer.ambiguous_item_ids == ["a", "b", "c"]
    assert answer.ambiguity is Ambiguity.CANDIDATES
    assert answer.confidence == pytest.approx(0.6) and answer.in_catalog == pytest.approx(0.995)
    lower = calibrator.assess(_items("a", "b", "c", "d"), False, SIBLINGS, min_confidence=0.85)
    assert lower.verdict is Verdict.AMBIGUOUS and lower.ambiguous_item_ids == ["a", "b"]
    identified = calibrator.assess(_items("a", "b", "c"), False, SIBLINGS, min_confidence=0.5)
    assert identified.verdict is Verdict.IDENTIFIED and identified.ambiguity is Ambiguity.UNSPECIFIED
    unsure = (_constant_head(1, 0.2), _constant_head(2, 0.3), _constant_head(3, 0.4))
    # nothing vouched for, and no evidence of absence: not sure, which is not "not ours"
    answer = Calibrator(unsure, 0.99).assess(_items("a", "b", "c", "d"), False, SIBLINGS)
    assert answer.verdict is Verdict.AMBIGUOUS and answer.ambiguous_item_ids == ["a", "b", "c"]
    assert answer.ambiguity is Ambiguity.UNSURE
    looks_known = Calibrator(unsure, 0.99, absent_threshold=0.35).assess(_items("a", "b"), False, SIBLINGS)
    assert looks_known.verdict is Verdict.AMBIGUOUS and looks_known.ambiguous_item_ids == ["a", "b"]
    absent = Calibrator(unsure, 0.99, absent_threshold=0.4)
    answer = absent.assess(_items("a", "b", "c", "d"), False, SIBLINGS)
    assert answer.verdict is Verdict.NOT_IN_CATALOG and answer.ambiguous_item_ids == []
    assert answer.ambiguity is Ambiguity.UNSPECIFIED
    assert Calibrator(unsure, 0.99).assess([], False, SIBLINGS).verdict is Verdict.NOT_IN_CATALOG


def test_not_in_catalog_is_answered_where_calibrations_unknown_items_reach_its_precision():
    in_catalog = np.array([0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8, 0.9, 0.95])
    known = np.array([0, 0, 0, 1, 0, 1, 1, 1, 1, 1], bool)
    threshold, stats = absence_point(in_catalog, known, 0.95, 0.4)  # calibration's own share: weights 1
    assert threshold == 0.15 and stats["not_in_catalog"] == 3  # one more would take a known item
    assert stats["unknown_answered"] == 0.75 and stats["known_answered"] == 0.0
    assert stats["precision"] == 1.0 and stats["precision_lower_95"] < 0.95
    threshold, stats = absence_point(in_catalog, known, 0.75, 0.4)
    assert threshold == 0.3 and stats["precision"] == pytest.approx(0.8)
    # weighed to fewer unknown items than calibration's 0.4, the known one among them weighs more
    threshold, stats = absence_point(in_catalog, known, 0.75, 0.1)
    assert threshold == 0.15 and stats["expected_unknown_share"] == 0.1
    # 4 unknown and 1 known answer: 0.8 raw, weighed 4 * 0.25 / (4 * 0.25 + 1.5) = 0.4; its bound follows
    threshold, stats = absence_point(in_catalog, known, 0.4, 0.1)
    assert threshold == 0.3 and stats["precision"] == pytest.approx(0.4)
    assert stats["precision_lower_95"] == pytest.approx(precision_lower_bound(2, 5))
    threshold, stats = absence_point(in_catalog, np.ones(10, bool), 0.95, 0.1)
    assert threshold is None and "no calibration answer of an item left out" in stats["why"]
    threshold, stats = absence_point(in_catalog[::-1].copy(), known, 0.95, 0.4)  # unknowns look known
    assert threshold is None and "no threshold reaches precision 0.95" in stats["why"]
    # a threshold placed on one set of claims, applied to the answers' best claims of both sets: the
    # answers that the other set vouches for above it (the first two) are no longer taken
    vouched = np.r_[0.5, 0.5, in_catalog[2:]]
    figures = absence_figures(vouched, known, 0.15, 0.95, 0.4)
    assert figures["not_in_catalog"] == 1 and figures["unknown_answered"] == 0.25
    assert figures["precision"] == 1.0 and figures["known_answered"] == 0.0
    threshold, stats = absence_point(in_catalog, known, 0.95, 0.4)
    assert absence_figures(in_catalog, known, threshold, 0.95, 0.4) == stats  # its own figures, one rule
    assert absence_figures(in_catalog, known, None, 0.95, 0.4)["not_in_catalog"] == 0
    # a threshold is kept only where its answers are of unknown items more often than not beyond
    # chance: 3 right of 3 (lower bound 0.53) are, 2 of 2 (0.42) are not, nor is no answer
    assert thin_absence_evidence(stats) == ""
    two = absence_figures(in_catalog, known, 0.1, 0.95, 0.4)
    assert two["not_in_catalog"] == 2 and "takes 2 answers out of fold, too few" in thin_absence_evidence(two)
    assert "(95% lower bound 0.425)" in thin_absence_evidence(two)
    assert "no answer" in thin_absence_evidence(absence_figures(in_catalog, known, 0.01, 0.95, 0.4))


def test_without_unknown_items_known_ones_left_out_stand_in_for_them():
    def fitted_without_unknowns(unrecognisable: int) -> Calibrator:
        # no query of an unknown item: ``unrecognisable`` photos of known items with the flat,
        # unsupported scores of an unknown item's photo
        evidence = [
            replace(ev, query=LabelledQuery(ev.query.query_id, str(ITEMS[n % len(ITEMS)])))
            if ev.truth.startswith("new-") else ev
            for n, ev in enumerate(synthetic_evidence(unknown=unrecognisable))
        ]  # fmt: skip
        fusion = Fusion("linear", weight=0.5)
        calibrator, why = fit_calibrator(evidence, INDEX, 8, fusion, [True] * len(evidence))
        assert why == "" and calibrator is not None and calibrator.stats["unknown_queries"] == 0
        # the heads learned from every left-out answer, weighed to 0.1 / 0.9 of the queries
        assert calibrator.stats["stand_in_unknown_queries"] == len(evidence)
        assert calibrator.stats["stand_in_weight"] == pytest.approx(1 / 9)
        absent = calibrator.stats["absence_point"]
        assert absent["left_out_answers"] == len(evidence) and absent["expected_unknown_share"] == 0.1
        return calibrator

    def rates(calibrator: Calibrator) -> dict[str, float]:
        fresh = synthetic_evidence(seed=1)
        results = _assessments(calibrator, fresh)
        new = np.array([ev.truth.startswith("new-") for ev in fresh])
        verdicts = np.array([a.verdict.name for _, a in results])
        return {
            "unknown absent": float(np.mean(verdicts[new] == "NOT_IN_CATALOG")),
            "unknown identified": float(np.mean(verdicts[new] == "IDENTIFIED")),
            "known absent": float(np.mean(verdicts[~new] == "NOT_IN_CATALOG")),
            "known identified": float(np.mean(verdicts[~new] == "IDENTIFIED")),
        }

    # every calibration answer right: before, nothing to calibrate; the stand-ins are its wrong answers
    clean = fitted_without_unknowns(0)
    assert clean.absent_threshold is not None and clean.stats["absence_point"]["precision"] >= 0.95
    figures = rates(clean)
    assert figures["unknown absent"] > 0.5 and figures["unknown identified"] == 0.0
    assert figures["known absent"] <= 0.05 and figures["known identified"] > 0.5
    # known items whose photos look as unknown as the left-out answers: absence is no longer evidenced
    many = fitted_without_unknowns(30)
    assert many.absent_threshold is None or many.absent_threshold < clean.absent_threshold
    assert rates(many)["unknown absent"] < figures["unknown absent"]


def test_leaving_an_item_out_drops_its_references_and_their_geometric_scores():
    ev = synthetic_evidence(known=1, unknown=0)[0]
    left = leave_item_out(ev, ITEMS)
    assert left.truth == f"{ev.truth}{LEFT_OUT_SUFFIX}" and ev.truth not in ITEMS[left.ref_ids].tolist()
    assert len(left.ref_ids) == len(ev.ref_ids) - 1 and len(left.geo) == len(ev.geo) - 1
    kept = ITEMS[ev.ref_ids] != ev.truth
    np.testing.assert_array_equal(left.geo, ev.geo[kept[: len(ev.geo)]])
    np.testing.assert_array_equal(left.ref_scores, ev.ref_scores[kept])


def test_an_item_alone_in_its_catalog_leaves_no_left_out_answer():
    index = CatalogIndex(build_flat_index(np.eye(1, 4, dtype=np.float32)), ["only"])
    rng = np.random.default_rng(0)
    known = [_evidence("only", [rng.uniform(0.5, 0.9)], [rng.uniform(0.4, 1.0)], f"k{n}") for n in range(30)]
    unknown = [_evidence(f"new-{n}", [rng.uniform(0.1, 0.6)], [0.0], f"u{n}") for n in range(15)]
    fusion = Fusion("linear", weight=0.5)
    left, _ = left_out_rows(known, index, 8, fusion, [True] * len(known))
    assert len(left.query) == 0  # before: 30 answers of no item, taken for unknown items' photos
    # its photos alone have no wrong answer to calibrate on (before: a NOT_IN_CATALOG threshold
    # "evidenced" by those empty answers, which are NOT_IN_CATALOG whatever the heads say)
    calibrator, why = fit_calibrator(known, index, 8, fusion, [True] * len(known))
    assert calibrator is None and "nothing to calibrate" in why
    calibrator, why = fit_calibrator(known + unknown, index, 8, fusion, [True] * 45)
    assert why == "" and calibrator.stats["absence_point"]["left_out_answers"] == 0


def test_answer_features_compare_the_claimed_items_with_the_others():
    items = [
        RankedItem("a", 0.9, 0.8, 0.7, 1, 0),
        RankedItem("b", 0.8, 0.85, 0.2, 2, 1),
        RankedItem("c", 0.1, 0.5, None, 3, 2),
    ]
    sib = np.array([0.5, 0.3, 0.9])  # of references 0, 1, 2
    no_text = [0.0, 0.0]  # the words were not read
    first = answer_features(items, 1, True, sib).tolist()
    assert first == pytest.approx([0.8, -0.05, 0.7, 0.5, 1.0, 0.3, *no_text])
    assert answer_features(items, 2, True, sib).tolist() == pytest.approx(
        [0.85, 0.35, 0.7, 0.7, 1.0, 0.55, *no_text]
    )
    unranked = answer_features(items, 1, False, sib).tolist()
    assert unranked == pytest.approx([0.8, -0.05, 0, 0, 0, 0.3, *no_text])
    items[0].text, items[1].text = TextMatch(0.6, ("vanilla",), ()), TextMatch(-0.2, (), ("vanilla",))
    assert answer_features(items, 1, True, sib)[-2:].tolist() == pytest.approx([0.6, 0.8])


def test_calibrator_round_trips_through_the_manifest_and_refuses_bad_sections(fitted):
    again = Calibrator.from_manifest(fitted.as_dict())
    for items, a in _assessments(fitted, synthetic_evidence(seed=3, known=10, unknown=5)):
        b = again.assess(items, True, SIBLINGS)
        assert (b.verdict, b.listed_confidences) == (a.verdict, a.listed_confidences)
    assert Calibrator.from_manifest(None) is None
    section = fitted.as_dict()
    with pytest.raises(BundleError, match="features"):
        Calibrator.from_manifest({**section, "features": ["score_2d"]})
    with pytest.raises(BundleError, match="claim"):
        Calibrator.from_manifest({**section, "heads": section["heads"][1:]})
    with pytest.raises(BundleError, match="coefficients"):
        Calibrator.from_manifest({**section, "heads": [{**section["heads"][0], "coefficients": [1.0]}]})


def _first_head(**change) -> Callable[[dict], dict]:
    """A change of a calibrator's section: its first head's ``change``d."""
    return lambda section: {"heads": [{**section["heads"][0], **change}, *section["heads"][1:]]}


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda _: {"threshold": math.nan}, "threshold nan"),  # before: loaded, never IDENTIFIED
        (lambda _: {"threshold": -1.0}, "threshold -1.0"),  # before: every answer IDENTIFIED
        (lambda _: {"absent_threshold": 5.0}, "absent threshold 5.0"),  # before: unsure read NOT_IN_CATALOG
        (lambda _: {"heads": []}, "no heads"),  # before: loaded, then every answer crashed
        (lambda _: {"heads": [[1.0]]}, "not a mapping"),  # before: AttributeError
        (lambda s: {"heads": [*s["heads"], {**s["heads"][-1], "listed": 4}]}, "at most 3"),  # 4 listed
        (_first_head(scale=[0.0] * len(ANSWER_FEATURES)), "scales must be positive"),
        (_first_head(coefficients=[math.inf] * (len(ANSWER_FEATURES) + 1)), "finite"),
        (_first_head(isotonic=[[2.0, 1.0], [0.1, 0.9]]), "ascending logits"),
        (_first_head(isotonic=[[1.0, 2.0], [0.1, 1.5]]), r"probabilities in \[0, 1\]"),
    ],
)
def test_a_calibrator_with_malformed_values_is_refused_naming_them(fitted, change, named):
    section = fitted.as_dict()
    with pytest.raises(BundleError, match=named):
        Calibrator.from_manifest({**section, **change(section)})


def test_an_older_bundles_calibrator_reads_the_features_it_was_fitted_on():
    old = ["score_2d", "lead_2d", "geometric", "lead_geometric", "reranked"]  # before over_siblings_2d
    head = Head(1, (0.0,) * 5, (1.0,) * 5, (10.0, 0.0, 0.0, 0.0, 0.0, -5.0))  # logit 10 * score_2d - 5
    section = {"features": old, "threshold": 0.5, "heads": [head.as_dict()]}
    calibrator = Calibrator.from_manifest(section)
    assert calibrator.features == tuple(old) and calibrator.as_dict()["features"] == old
    answer = calibrator.assess(_items("a", "b"), False, np.array([5.0, 5.0]))  # siblings unread
    assert answer.confidence == pytest.approx(1 / (1 + math.exp(-5.0)))
    for bad in (["score_2d", "colour"], ["score_2d", "score_2d"], []):
        with pytest.raises(BundleError, match="features"):
            Calibrator.from_manifest({**section, "features": bad})


def test_no_calibrator_without_wrong_answers_or_enough_queries():
    fusion = Fusion("linear", weight=0.5)
    unknown = synthetic_evidence(known=0, unknown=30)  # (a calibration of known items has the stand-ins)
    calibrator, why = fit_calibrator(unknown, INDEX, 8, fusion, [True] * len(unknown))
    assert calibrator is None and why.startswith("every calibration answer is wrong")
    assert "add queries of the catalog's items" in why
    few = synthetic_evidence(known=8, unknown=4)
    calibrator, why = fit_calibrator(
        few, INDEX, 8, fusion, [True] * len(few), ConfidenceConfig(min_queries=20)
    )
    assert calibrator is None and "at least 20" in why
    with pytest.raises(ValueError, match="target precision"):
        fit_calibrator(few, INDEX, 8, fusion, [True] * len(few), ConfidenceConfig(target_precision=0.0))
    # every fold holds out a query: more folds than queries are named (before: "at least 0")
    many_folds = ConfidenceConfig(min_queries=0, folds=13)
    calibrator, why = fit_calibrator(few, INDEX, 8, fusion, [True] * len(few), many_folds)
    assert calibrator is None and "12 calibration queries, at least 13" in why
    for folds in (0, 1):  # before: a crash deep in the fit (no fold, or one that trains on nothing)
        with pytest.raises(ValueError, match="at least 2 folds"):
            ConfidenceConfig(folds=folds)


def test_a_querys_answers_on_its_first_views_count_as_that_one_query():
    views = [Path(f"v{n}.jpg") for n in range(3)]
    queries = [LabelledQuery("q3", "a", views), LabelledQuery("q1", "b", views[:1])]
    assert [(q.query_id, q.images) for q in view_prefixes(queries)] == [
        ("q3", views[:1]), ("q3", views[:2])
    ]  # fmt: skip
    few = synthetic_evidence(known=8, unknown=4)
    with_prefixes = few + [replace(ev, geo=ev.geo * 0.5) for ev in few] * 2  # same ids: first views
    assert query_groups(with_prefixes).tolist() == list(range(12)) * 3
    fusion = Fusion("linear", weight=0.5)
    calibrator, why = fit_calibrator(
        with_prefixes, INDEX, 8, fusion, [True] * len(with_prefixes), ConfidenceConfig(min_queries=20)
    )
    assert calibrator is None and "12 calibration queries" in why  # 36 answers, 12 queries


def test_a_querys_first_view_answers_share_its_fold():
    evidence = synthetic_evidence()
    again = list(evidence)  # the same answers under the same ids, as a query's first views would be
    fusion = Fusion("linear", weight=0.5)
    calibrator, why = fit_calibrator(evidence + again, INDEX, 8, fusion, [True] * 2 * len(evidence))
    assert why == "" and calibrator.stats["queries"] == len(evidence)
    assert calibrator.stats["unknown_queries"] == 30
    rows = answer_rows(evidence + again, INDEX, 8, fusion, [True] * 2 * len(evidence))
    group = query_groups(evidence + again)[rows.query]
    p, _ = out_of_fold(rows.features[0], rows.labels[0], group, 1, "logistic", 5, 0)
    half = len(p) // 2
    # held out together, a query's copies get one head's prediction; in other folds, other heads'
    assert np.array_equal(p[:half], p[half:])
    p_apart, _ = out_of_fold(rows.features[0], rows.labels[0], rows.query, 1, "logistic", 5, 0)
    assert not np.allclose(p_apart[:half], p_apart[half:])


def test_isotonic_regression_pools_adjacent_violators():
    z, y = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 1.0, 0.0, 1.0])
    knots, values = isotonic_knots(z, y)
    assert knots == pytest.approx((1.0, 2.5, 4.0)) and values == pytest.approx((0.0, 0.5, 1.0))
    rng = np.random.default_rng(0)
    z = rng.normal(size=200)
    _, values = isotonic_knots(z, (rng.random(200) < 1 / (1 + np.exp(-2 * z))).astype(float))
    assert np.all(np.diff(values) > 0)


def test_isotonic_regression_pools_tied_logits_whatever_their_order():
    # two answers of one logit, one right: 0.5 in either order (before, 1.0 where the right one came last)
    for y in ([0.0, 1.0], [1.0, 0.0]):
        knots = isotonic_knots(np.array([1.0, 1.0]), np.array(y))
        assert np.interp(1.0, *knots) == pytest.approx(0.5)
    z = np.array([0.0, 1.0, 1.0, 1.0, 2.0])
    for y in ([0, 0, 0, 1, 1], [0, 1, 0, 0, 1]):  # one right of the three at 1 (before: 0.4, 1 / 3)
        assert np.interp(1.0, *isotonic_knots(z, np.array(y, float))) == pytest.approx(1 / 3)


def test_operating_point_is_the_lowest_threshold_reaching_the_precision_and_the_target_itself():
    p, correct = np.array([0.999, 0.995, 0.993, 0.991]), np.array([1, 1, 0, 1], bool)
    threshold, point = operating_point(p, correct, 0.99)
    assert (threshold, point["precision"], point["coverage"], point["identified"]) == (0.995, 1.0, 0.5, 2)
    assert point["precision_lower_95"] == pytest.approx(precision_lower_bound(2, 2))
    p = np.array([0.9, 0.8, 0.7, 0.6])
    assert operating_point(p, correct, 0.7)[0] == 0.8  # 3 of 4 down to 0.6 reach 0.7, but 0.6 < 0.7
    assert operating_point(p, correct, 0.5)[0] == 0.6
    assert operating_point(np.array([0.999, 0.98]), np.array([1, 1], bool), 0.99)[0] == 0.999
    assert operating_point(p, ~correct, 0.99) == (
        UNREACHABLE,
        {"precision": None, "precision_lower_95": None, "coverage": 0.0, "identified": 0},
    )
    tied = operating_point(np.array([0.9, 0.9, 0.5]), np.array([1, 0, 1], bool), 0.99)
    assert tied[0] == UNREACHABLE  # a tie cannot be split


def test_a_weight_counts_as_that_many_copies_of_the_answer():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(40, 2)), (rng.random(40) < 0.5).astype(float)
    twice = np.r_[np.arange(40), np.arange(10)]  # the first ten answers twice
    weight = np.r_[np.full(10, 2.0), np.ones(30)]
    np.testing.assert_allclose(fit_logistic(x, y, sample_weight=weight), fit_logistic(x[twice], y[twice]))
    z = x[:, 0]
    np.testing.assert_allclose(isotonic_knots(z, y, weight), isotonic_knots(z[twice], y[twice]))
    p, correct = np.array([0.999, 0.995, 0.993, 0.991]), np.array([1, 1, 0, 1], bool)
    weighed = operating_point(p, correct, 0.5, np.array([1.0, 1.0, 3.0, 1.0]))
    copies = operating_point(np.r_[p, 0.993, 0.993], np.r_[correct, False, False], 0.5)
    assert weighed[0] == copies[0] == 0.991 and weighed[1]["precision"] == copies[1]["precision"] == 0.5
    assert weighed[1]["coverage"] == copies[1]["coverage"] == 1.0


def test_calibration_error_auroc_and_risk_coverage():
    assert expected_calibration_error([0.95] * 20, [True] * 19 + [False]) == pytest.approx(0.0)
    assert expected_calibration_error([1.0, 0.0], [False, True]) == pytest.approx(1.0)
    assert auroc([0.9, 0.8, 0.2, 0.1], [True, True, False, False]) == 1.0
    assert auroc([0.1, 0.2, 0.8], [True, True, False]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    with pytest.raises(ValueError, match="both classes"):
        auroc([0.1, 0.2], [True, True])
    curve = risk_coverage([0.9, 0.8, 0.7, 0.6], [True, True, False, True])
    assert curve == [(0.25, 0.0), (0.5, 0.0), (0.75, pytest.approx(1 / 3)), (1.0, 0.25)]
    long = risk_coverage(np.linspace(0, 1, 500), np.ones(500, bool))
    assert len(long) <= 50 and long[-1] == (1.0, 0.0)


def test_precision_lower_bound_is_wilsons_and_tightens_with_answers():
    assert precision_lower_bound(13, 13) == pytest.approx(13 / (13 + 1.645**2))  # all right: n / (n + z^2)
    assert precision_lower_bound(0, 0) is None
    bounds = [precision_lower_bound(n, n) for n in (10, 100, 1000)]
    assert bounds == sorted(bounds) and bounds[-1] > 0.99 > bounds[1]
    assert precision_lower_bound(50, 100) == pytest.approx(0.4185, abs=1e-3)
    with pytest.raises(ValueError, match="hits <= answers"):
        precision_lower_bound(3, 2)


def test_answers_to_show_a_precision_are_where_its_lower_bound_reaches_it():
    for target in (0.9, 0.99, 0.999):
        n = answers_to_show(target)
        assert precision_lower_bound(n, n) >= target > precision_lower_bound(n - 1, n - 1)
    assert answers_to_show(0.99) == 268 and answers_to_show(1.0) is None
    with pytest.raises(ValueError, match="precision in"):
        answers_to_show(0.0)


def test_calibrated_ece_is_what_sampling_alone_gives_and_shrinks_with_answers():
    rng = np.random.default_rng(1)
    few, many = rng.uniform(0.3, 1.0, 49), rng.uniform(0.3, 1.0, 2000)
    assert 0.07 < calibrated_ece(few) < 0.16  # a few dozen answers: near 0.1 from chance alone
    assert calibrated_ece(many) < 0.03
    assert calibrated_ece(few) == calibrated_ece(few)  # seeded
    assert calibrated_ece(np.ones(30)) == 0.0  # sure answers that are always right


def test_auroc_interval_brackets_the_auroc_and_narrows_with_queries():
    rng = np.random.default_rng(2)

    def sample(n: int) -> tuple[np.ndarray, np.ndarray]:
        known = rng.random(n) < 0.8
        return rng.normal(size=n) + 1.5 * known, known

    scores, known = sample(60)
    low, high = auroc_interval(scores, known)
    assert low <= auroc(scores, known) <= high and high - low > 0.1
    big_low, big_high = auroc_interval(*sample(3000))
    assert big_high - big_low < 0.05 and big_low < 0.86 < big_high  # the true AUROC of 1.5 sd: 0.856
    with pytest.raises(ValueError, match="both classes"):
        auroc_interval([0.1, 0.2], [True, True])


def test_auroc_interval_over_items_is_wider_when_an_items_photos_are_alike():
    rng = np.random.default_rng(3)
    items = np.repeat([f"known-{i}" for i in range(12)] + [f"new-{i}" for i in range(4)], 10)
    known = np.char.startswith(items.astype(str), "known")
    offset = {i: rng.normal() for i in sorted(set(items))}  # what one item's photos share (sorted: seeded)
    scores = np.array([offset[i] + 0.3 * rng.normal() for i in items]) + 1.5 * known
    by_query, by_item = auroc_interval(scores, known), auroc_interval(scores, known, items)
    assert by_item[0] <= auroc(scores, known) <= by_item[1]
    assert by_item[1] - by_item[0] > 1.5 * (by_query[1] - by_query[0])


def test_open_set_figures_count_verdicts_of_known_and_unknown_queries():
    V = Verdict
    figures = open_set_figures(
        [V.IDENTIFIED, V.IDENTIFIED, V.AMBIGUOUS, V.NOT_IN_CATALOG, V.NOT_IN_CATALOG],
        [Ambiguity.UNSPECIFIED] * 2 + [Ambiguity.LABEL] + [Ambiguity.UNSPECIFIED] * 2,
        [0.99, 0.98, 0.5, 0.1, 0.05],
        [0.99, 0.99, 0.9, 0.2, 0.1],
        [True, False, False, False, False],
        [True, True, True, False, False],
        ["a", "b", "c", "x", "y"],
    )
    assert figures["identified_precision"] == 0.5 and figures["identified_coverage"] == 0.4
    assert figures["identified_coverage_of_known"] == pytest.approx(2 / 3)
    assert figures["unknown_not_in_catalog_rate"] == 1.0 and figures["auroc_known_vs_unknown"] == 1.0
    assert figures["verdicts"] == {"unspecified": 0, "identified": 2, "ambiguous": 1, "not_in_catalog": 2}
    assert figures["ambiguous_by_why"] == {"label": 1, "candidates": 0, "unsure": 0}
    assert figures["identified_precision_lower_95"] == pytest.approx(precision_lower_bound(1, 2))
    assert figures["auroc_interval_90"] == [1.0, 1.0] and figures["ece_if_calibrated"] > 0


def test_risk_coverage_plot_is_drawn(tmp_path):
    import cv2

    from indexer.report import risk_coverage_plot

    V = Verdict
    figures = open_set_figures(
        [V.IDENTIFIED, V.NOT_IN_CATALOG, V.NOT_IN_CATALOG], [Ambiguity.UNSPECIFIED] * 3, [0.99, 0.4, 0.1],
        [0.99, 0.5, 0.2],
        [True, True, False], [True, True, False], ["a", "b", "x"],
    )  # fmt: skip
    risk_coverage_plot(figures, tmp_path / "risk.png")
    image = cv2.imread(str(tmp_path / "risk.png"))
    assert image is not None and image.shape[2] == 3 and (image < 250).any()


def test_answers_the_words_leave_unsettled_are_identified_at_no_threshold():
    from roboeye.text import CatalogText, words_of

    evidence = synthetic_evidence()
    fusion = Fusion("linear", weight=0.5)
    fired = [True] * len(evidence)
    plain, _ = fit_calibrator(evidence, INDEX, 8, fusion, fired)
    # every item of one brand, and no query's words read: no answer listing two items is settled
    one_brand = CatalogText({i: words_of([i]) for i in ITEMS.tolist()}, {i: "Acme" for i in ITEMS.tolist()})
    unread, why = fit_calibrator(evidence, INDEX, 8, fusion, fired, text=one_brand)
    assert why == "" and plain.stats["answers"]["identified_share"] > 0.3
    assert unread.stats["operating_point"]["identified"] == 0 and unread.threshold == UNREACHABLE
    assert unread.stats["answers"]["identified_share"] == 0.0
    assert [h.coefficients for h in unread.heads] == [h.coefficients for h in plain.heads]  # the same heads
