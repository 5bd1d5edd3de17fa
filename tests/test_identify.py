"""IdentifyEngine, the domain code behind Identify, on a real-photo bundle (coil100 subset): answers,
verdicts (the calibrator gate training publishes, bundles without one, the verdict counter)."""

import csv
import json
import math
import time
from dataclasses import replace

import numpy as np
import pytest
from prometheus_client import REGISTRY

from indexer.build import build_bundle
from indexer.csv_files import read_queries_csv
from indexer.evaluate import local_engine, run_queries, summarise
from indexer.gate_train import train_and_publish
from roboeye.answers import Ambiguity, IdentifyRequest, RerankPolicy, Verdict
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.bundle import read_manifest
from roboeye.confidence import ANSWER_FEATURES, Calibrator, Head
from roboeye.errors import InvalidInputError, RerankFailedError
from roboeye.gate import GateTrainingConfig, MarginRule
from roboeye.identify import IdentifyCatalog, IdentifyEngine
from roboeye.images import ImageLimits, decode_image
from services.common.convert import from_proto_identification, to_proto_identification
from services.embed_gate import server as embed_gate_server


@pytest.fixture(scope="module")
def engine(coil_root):
    return local_engine(coil_root)


@pytest.fixture(scope="module")
def query(coil_protocol):
    return read_queries_csv(coil_protocol[2])[0]


def _request(query, **kwargs):
    return IdentifyRequest(views=[p.read_bytes() for p in query.images], **kwargs)


def test_never_answers_from_2d_only(engine, query):
    answer = engine.identify(_request(query, top_k=3, policy=RerankPolicy.NEVER))
    assert len(answer.matches) == 3
    assert not answer.reranked and not answer.degraded
    assert all(m.geometric_score is None for m in answer.matches)
    assert [m.rank_2d for m in answer.matches] == [1, 2, 3]
    assert [m.score for m in answer.matches] == sorted((m.score for m in answer.matches), reverse=True)
    assert answer.catalog_version == engine.catalog.version
    assert answer.gate_probability is not None and 0.0 <= answer.gate_probability <= 1.0


def test_always_reranks_the_pool_and_keeps_scores_ordered(engine, query):
    answer = engine.identify(_request(query, top_k=5, policy=RerankPolicy.ALWAYS))
    assert answer.reranked
    assert answer.matches[0].geometric_score is not None
    scores = [m.score for m in answer.matches]
    assert scores == sorted(scores, reverse=True)
    fusion = engine.catalog.fusion
    top = answer.matches[0]
    if fusion.kind == "linear":  # the score of an item whose best reference is its 2D best
        w = fusion.weight
        geo_part = top.score - (1 - w) * top.score_2d
        assert 0.0 <= geo_part <= w * top.geometric_score + 1e-5
    assert answer.timings.rerank_seconds > 0 and answer.timings.total_seconds >= answer.timings.rerank_seconds


def test_auto_follows_the_gate(engine, query):
    answer = engine.identify(_request(query, policy=RerankPolicy.AUTO))
    fires = answer.gate_probability >= engine.catalog.gate.threshold
    assert answer.reranked == fires


def test_auto_follows_the_margin_rule_when_the_bundle_has_one(coil_root, query):
    catalog = IdentifyCatalog.load(coil_root)
    never = IdentifyEngine(catalog, _FailingReranker()).identify(_request(query, policy=RerankPolicy.NEVER))
    margin = never.scores_2d[0] - never.scores_2d[1]
    for max_margin, fires in ((margin + 1e-6, True), (margin - 1e-6, False)):
        ruled = replace(catalog, gate=MarginRule(max_margin, {}))
        answer = IdentifyEngine(ruled, _FailingReranker()).identify(_request(query, policy=RerankPolicy.AUTO))
        assert answer.gate_probability is None
        assert answer.degraded == fires  # the failing re-ranker was called exactly when the rule fired


def test_multi_view_query(engine, coil_protocol):
    queries = read_queries_csv(coil_protocol[2])
    views = [queries[i].images[0].read_bytes() for i in range(3)]
    answer = engine.identify(IdentifyRequest(views=views, policy=RerankPolicy.ALWAYS))
    assert answer.reranked and len(answer.matches) == 5


def test_container_gallery_restricts_the_answer(engine, query):
    candidates = ["obj002", "obj005", query.item_id]
    answer = engine.identify(
        _request(query, candidate_item_ids=candidates, top_k=10, policy=RerankPolicy.ALWAYS)
    )
    assert sorted(m.item_id for m in answer.matches) == sorted(set(candidates))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"views": []}, "no views"),
        ({"views": [b"x"] * 4}, "got 4 views, at most 3"),
        ({"top_k": 101}, "top_k is 101"),
        ({"top_k": -1}, "top_k is -1"),
        ({"candidate_item_ids": ["nope"]}, "not in the catalog: 'nope'"),
        ({"views": [b"garbage"]}, "view 1 is not a JPEG, PNG or WebP"),
    ],
)
def test_bad_requests_are_invalid_input(engine, query, kwargs, message):
    request = _request(query)
    for key, value in kwargs.items():
        setattr(request, key, value)
    with pytest.raises(InvalidInputError, match=message):
        engine.identify(request)


class _FailingReranker:
    calls = 0

    def rerank(self, catalog_version, views, reference_ids, timeout, read_text=False):
        self.calls += 1
        raise RerankFailedError("reranker_unavailable", "connection refused")


def test_reranker_failure_degrades_to_the_2d_ranking(coil_root, engine, query):
    failing = IdentifyEngine(IdentifyCatalog.load(coil_root), _FailingReranker())
    answer = failing.identify(_request(query, policy=RerankPolicy.ALWAYS))
    expected = engine.identify(_request(query, policy=RerankPolicy.NEVER))
    assert answer.degraded and answer.degraded_reason == "reranker_unavailable" and not answer.reranked
    assert [m.item_id for m in answer.matches] == [m.item_id for m in expected.matches]
    # the same 2D search in one process (equal; allclose's default bounds spare the memory layout)
    assert np.allclose([m.score for m in answer.matches], [m.score for m in expected.matches])


def test_no_time_left_skips_reranking(coil_root, query):
    reranker = _FailingReranker()
    engine = IdentifyEngine(IdentifyCatalog.load(coil_root), reranker)
    answer = engine.identify(_request(query, policy=RerankPolicy.ALWAYS, deadline=time.monotonic() - 1))
    assert answer.degraded and answer.degraded_reason == "deadline" and reranker.calls == 0


class _Recording:
    """The real re-ranker, recording which references each call sends."""

    def __init__(self, reranker):
        self.reranker, self.sent = reranker, []

    def rerank(self, catalog_version, views, reference_ids, timeout, read_text=False):
        self.sent.append(list(reference_ids))
        return self.reranker.rerank(catalog_version, views, reference_ids, timeout, read_text)


def test_stage_two_verifies_only_the_pool_references_within_the_margin(engine, query):
    catalog = engine.catalog
    views = [decode_image(path.read_bytes(), ImageLimits()) for path in query.images]
    embedding, _ = catalog.embedder.embed_queries_and_features([views])[0]
    stage = catalog.stage_one(embedding, catalog.pool_size)
    margin = float(stage.ref_scores[0] - stage.ref_scores[2]) + 1e-6  # the first three references
    content = catalog.manifest.content
    content = replace(content, rerank=replace(content.rerank, pool_margin=margin))
    manifest = replace(catalog.manifest, content=content)
    recording = _Recording(engine.reranker)
    narrow = IdentifyEngine(replace(catalog, manifest=manifest), recording)
    answer = narrow.identify(_request(query, policy=RerankPolicy.ALWAYS))
    assert recording.sent == [stage.ref_ids[:3].tolist()] and answer.reranked
    assert answer.references_verified == 3
    by_item = {m.item_id: m for m in answer.matches}
    unverified = {catalog.index.item_of_reference[r] for r in stage.ref_ids[3 : catalog.pool_size].tolist()}
    unverified -= {catalog.index.item_of_reference[r] for r in stage.ref_ids[:3].tolist()}
    assert unverified & by_item.keys()  # items the margin left unverified are in the answer
    assert all(by_item[i].geometric_score == 0.0 for i in unverified if i in by_item)


KNOWN = 6  # of the subset's 8 objects; the other two are not in the catalog


def _constant(listed: int, probability: float) -> Head:
    f = len(ANSWER_FEATURES)
    return Head(listed, (0.0,) * f, (1.0,) * f, (0.0,) * f + (math.log(probability / (1 - probability)),))


def test_a_bundle_without_calibrator_answers_unspecified(engine, query):
    assert engine.catalog.calibrator is None  # 16 calibration queries: fewer than a calibrator needs
    answer = engine.identify(_request(query, min_confidence=0.5))
    assert answer.verdict is Verdict.UNSPECIFIED and answer.confidence is None
    assert answer.matches and answer.ambiguous_item_ids == []


def test_the_engine_gives_the_calibrators_verdict(engine, query):
    heads = (_constant(1, 0.9), _constant(2, 0.97), _constant(3, 0.99))
    calibrated = IdentifyEngine(replace(engine.catalog, calibrator=Calibrator(heads, 0.8)), engine.reranker)
    answer = calibrated.identify(_request(query, top_k=2, policy=RerankPolicy.NEVER))
    assert answer.verdict is Verdict.IDENTIFIED and answer.confidence == pytest.approx(0.9)
    assert answer.confidence_threshold == 0.8 and answer.in_catalog_confidence == pytest.approx(0.99)
    assert not answer.another_view_may_settle  # IDENTIFIED: nothing to settle
    stricter = calibrated.identify(_request(query, top_k=1, min_confidence=0.95))
    assert stricter.verdict is Verdict.AMBIGUOUS and stricter.confidence_threshold == 0.95
    assert stricter.another_view_may_settle and len(query.images) < 3
    wire = from_proto_identification(to_proto_identification(stricter))
    assert wire.another_view_may_settle and wire.verdict is Verdict.AMBIGUOUS
    assert stricter.ambiguity is wire.ambiguity is Ambiguity.CANDIDATES  # one of the two listed
    three = IdentifyRequest(views=[query.images[0].read_bytes()] * 3, top_k=1, min_confidence=0.95)
    all_views = calibrated.identify(three)
    assert all_views.verdict is Verdict.AMBIGUOUS and not all_views.another_view_may_settle
    assert stricter.ambiguous_item_ids[:1] == [stricter.matches[0].item_id]
    assert len(stricter.ambiguous_item_ids) == 2  # listed although top_k is 1
    unsure = calibrated.identify(_request(query, min_confidence=0.995))  # no evidence of absence
    assert unsure.verdict is Verdict.AMBIGUOUS and len(unsure.ambiguous_item_ids) == 3
    assert from_proto_identification(to_proto_identification(unsure)).ambiguity is Ambiguity.UNSURE
    absent = Calibrator(heads, 0.8, absent_threshold=0.99)  # answers like this were of unknown items
    refused = IdentifyEngine(replace(engine.catalog, calibrator=absent), engine.reranker).identify(
        _request(query, min_confidence=0.995)
    )
    assert refused.verdict is Verdict.NOT_IN_CATALOG and refused.ambiguous_item_ids == []
    with pytest.raises(InvalidInputError, match="min_confidence is 1.5"):
        calibrated.identify(_request(query, min_confidence=1.5))


def test_verdicts_are_counted(engine, query):
    def count(verdict: str) -> float:
        return REGISTRY.get_sample_value("roboeye_verdicts_total", {"verdict": verdict}) or 0.0

    def observed(histogram: str, le: str = "+Inf") -> float:
        return REGISTRY.get_sample_value(f"{histogram}_bucket", {"le": le}) or 0.0

    before = count("unspecified")
    scores, confidences = observed("roboeye_answer_top_score_2d"), observed("roboeye_answer_confidence")
    answer = engine.identify(_request(query))
    embed_gate_server._observe(answer, RerankPolicy.AUTO)
    assert count("unspecified") == before + 1
    assert observed("roboeye_answer_top_score_2d") == scores + 1
    assert observed("roboeye_answer_confidence") == confidences  # no calibrator, no confidence
    calibrated = replace(answer, confidence=0.97)
    low, high = observed("roboeye_answer_confidence", "0.95"), observed("roboeye_answer_confidence", "0.99")
    embed_gate_server._observe(calibrated, RerankPolicy.AUTO)
    assert observed("roboeye_answer_confidence", "0.95") == low  # 0.97 is above the 0.95 bucket
    assert observed("roboeye_answer_confidence", "0.99") == high + 1
    label = REGISTRY.get_sample_value("roboeye_ambiguous_answers_total", {"ambiguity": "label"})
    held_back = replace(answer, verdict=Verdict.AMBIGUOUS, ambiguity=Ambiguity.LABEL)
    embed_gate_server._observe(held_back, RerankPolicy.AUTO)
    assert REGISTRY.get_sample_value("roboeye_ambiguous_answers_total", {"ambiguity": "label"}) == label + 1
    verified = observed("roboeye_rerank_references", "4.0"), observed("roboeye_rerank_references")
    embed_gate_server._observe(replace(answer, references_verified=3), RerankPolicy.AUTO)
    embed_gate_server._observe(replace(answer, references_verified=0), RerankPolicy.AUTO)  # none scored
    assert (observed("roboeye_rerank_references", "4.0"), observed("roboeye_rerank_references")) == (
        verified[0] + 1,
        verified[1] + 1,
    )


def test_gate_training_publishes_a_calibrator_that_refuses_unknown_items(tmp_path, coil_protocol, capsys):
    catalog_csv, train_csv, test_csv = coil_protocol
    with open(catalog_csv, newline="") as handle:
        rows = list(csv.reader(handle))
    items = sorted({r[0] for r in rows[1:]})[:KNOWN]
    with open(tmp_path / "catalog.csv", "w", newline="") as handle:
        csv.writer(handle).writerows([rows[0]] + [r for r in rows[1:] if r[0] in items])
    root = tmp_path / "root"
    build_bundle(
        tmp_path / "catalog.csv", root, RootSiftVladEmbedder(), SiftRansacScorer(), progress=lambda _: None
    )
    queries = read_queries_csv(train_csv) + read_queries_csv(test_csv)  # 40, 10 of them of unknown items
    config = GateTrainingConfig(pool_sizes=(8,), fusion_weights=(0.1,))  # the fallback K and w
    said: list[str] = []
    manifest = train_and_publish(root, queries, config, progress=said.append)
    section = read_manifest(manifest.directory).content.confidence
    assert section["stats"]["queries"] == 40 and section["stats"]["unknown_queries"] == 10
    point = section["stats"]["operating_point"]  # 40 queries cannot show a precision of 0.99
    assert point["precision_lower_95"] is None or point["precision_lower_95"] < 0.99
    assert any("cannot show precision 0.99 (that takes 268 right IDENTIFIED answers)" in m for m in said)
    low, high = section["stats"]["auroc_interval_90"]
    assert any(f"(90% interval over items {low:.3f}-{high:.3f})" in m for m in said)
    assert section["stats"]["target_precision"] == 0.99 and 0.0 < section["threshold"] <= 1.0
    answers = section["stats"]["answers"]  # what the drift alert and its dashboard compare with
    assert answers["identified_share"] == point["coverage"] and answers["count"] == 40
    for name in ("top_score_2d", "confidence"):
        cumulative = answers[name]["cumulative"]
        assert cumulative == sorted(cumulative) and cumulative[-1] == answers["count"]  # all at most 1
    published = [m for m in said if m.startswith("NOT_IN_CATALOG")]
    assert len(published) == 1 and ("never" in published[0]) == (section["absent_threshold"] is None)
    assert manifest.content.gate.training["queries"] == 30  # the gate learns from known items only
    engine = local_engine(root)
    outcomes = run_queries(engine.identify, queries, RerankPolicy.AUTO, top_k=5)
    figures = summarise(outcomes, set(items))["open_set"]
    assert figures["unknown_queries"] == 10 and figures["auroc_known_vs_unknown"] > 0.8
    if figures["identified_precision"] is not None:  # on its own calibration queries
        assert figures["identified_precision"] >= 0.9

    # the ablation's Recall@k is over the catalog's items too, as the policy run's; its open set over all
    from roboeye_cli import main as cli

    run = ["eval", "--bundle", str(root), "--queries", str(test_csv), "--json"]
    assert cli.main([*run, "--policy", "never"]) == 0
    policy = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert cli.main([*run, "--ablation"]) == 0
    ablation = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    [two_d] = [r for r in ablation["rows"] if r["row"] == "2D only"]
    assert (two_d["recall@1"], two_d["mrr"]) == (policy["recall@1"], policy["mrr"]) and policy["recall@1"] > 0
    assert ablation["open_set"]["unknown_queries"] == policy["open_set"]["unknown_queries"] > 0


def test_the_served_catalogs_calibration_share_is_published_for_the_drift_alert():
    from types import SimpleNamespace

    from services.common.bundle_holder import publish_catalog_metrics

    def served(confidence: dict | None) -> SimpleNamespace:
        content = SimpleNamespace(
            embedder=SimpleNamespace(backend="e"), scorer=SimpleNamespace(backend="s"), item_count=3,
            confidence=confidence,
        )  # fmt: skip
        return SimpleNamespace(manifest=SimpleNamespace(version="v1", created_at="2026-12-18T00:00:00+00:00",
                                                        content=content))  # fmt: skip

    def share() -> float | None:
        return REGISTRY.get_sample_value("roboeye_calibration_identified_share", {"service": "drift_test"})

    publish_catalog_metrics("drift_test", served({"stats": {"answers": {"identified_share": 0.4}}}))
    assert share() == 0.4
    publish_catalog_metrics("drift_test", served(None))  # a catalog without a calibrator: NaN, never alerts
    assert math.isnan(share())
