"""IdentifyEngine, the domain code behind Identify, on a real-photo bundle (coil100 subset)."""

import time
from dataclasses import replace

import numpy as np
import pytest

from indexer.csv_files import read_queries_csv
from indexer.evaluate import local_engine
from roboeye.errors import InvalidInputError, RerankFailedError
from roboeye.gate import MarginRule
from roboeye.identification import IdentifyRequest, RerankPolicy
from roboeye.identify import IdentifyCatalog, IdentifyEngine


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

    def rerank(self, catalog_version, views, reference_ids, timeout):
        self.calls += 1
        raise RerankFailedError("reranker_unavailable", "connection refused")


def test_reranker_failure_degrades_to_the_2d_ranking(coil_root, engine, query):
    failing = IdentifyEngine(IdentifyCatalog.load(coil_root), _FailingReranker())
    answer = failing.identify(_request(query, policy=RerankPolicy.ALWAYS))
    expected = engine.identify(_request(query, policy=RerankPolicy.NEVER))
    assert answer.degraded and answer.degraded_reason == "reranker_unavailable" and not answer.reranked
    assert [m.item_id for m in answer.matches] == [m.item_id for m in expected.matches]
    assert np.allclose([m.score for m in answer.matches], [m.score for m in expected.matches])


def test_no_time_left_skips_reranking(coil_root, query):
    reranker = _FailingReranker()
    engine = IdentifyEngine(IdentifyCatalog.load(coil_root), reranker)
    answer = engine.identify(_request(query, policy=RerankPolicy.ALWAYS, deadline=time.monotonic() - 1))
    assert answer.degraded and answer.degraded_reason == "deadline" and reranker.calls == 0
