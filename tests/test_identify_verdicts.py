"""Verdicts end to end on real photos (coil100 subset): the calibrator gate training publishes, the
engine's answers, bundles without a calibrator, and the verdict counter."""

import csv
import math
from dataclasses import replace

import pytest
from prometheus_client import REGISTRY

from indexer.build import build_bundle
from indexer.csv_files import read_queries_csv
from indexer.evaluate import local_engine, run_queries, summarise
from indexer.gate_train import train_and_publish
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.bundle import read_manifest
from roboeye.confidence import ANSWER_FEATURES, Calibrator, Head
from roboeye.errors import InvalidInputError
from roboeye.gate import GateTrainingConfig
from roboeye.identification import IdentifyRequest, RerankPolicy, Verdict
from roboeye.identify import IdentifyEngine
from services.embed_gate import server as embed_gate_server

KNOWN = 6  # of the subset's 8 objects; the other two are not in the catalog


def _constant(listed: int, probability: float) -> Head:
    f = len(ANSWER_FEATURES)
    return Head(listed, (0.0,) * f, (1.0,) * f, (0.0,) * f + (math.log(probability / (1 - probability)),))


@pytest.fixture(scope="module")
def engine(coil_root):
    return local_engine(coil_root)


@pytest.fixture(scope="module")
def query(coil_protocol):
    return read_queries_csv(coil_protocol[2])[0]


def _request(query, **kwargs):
    return IdentifyRequest(views=[p.read_bytes() for p in query.images], **kwargs)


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
    stricter = calibrated.identify(_request(query, top_k=1, min_confidence=0.95))
    assert stricter.verdict is Verdict.AMBIGUOUS and stricter.confidence_threshold == 0.95
    assert stricter.ambiguous_item_ids[:1] == [stricter.matches[0].item_id]
    assert len(stricter.ambiguous_item_ids) == 2  # listed although top_k is 1
    refused = calibrated.identify(_request(query, min_confidence=0.995))
    assert refused.verdict is Verdict.NOT_IN_CATALOG
    with pytest.raises(InvalidInputError, match="min_confidence is 1.5"):
        calibrated.identify(_request(query, min_confidence=1.5))


def test_verdicts_are_counted(engine, query):
    def count(verdict: str) -> float:
        return REGISTRY.get_sample_value("roboeye_verdicts_total", {"verdict": verdict}) or 0.0

    before = count("unspecified")
    embed_gate_server._observe(engine.identify(_request(query)), RerankPolicy.AUTO)
    assert count("unspecified") == before + 1


def test_gate_training_publishes_a_calibrator_that_refuses_unknown_items(tmp_path, coil_protocol):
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
    manifest = train_and_publish(root, queries, config, progress=lambda _: None)
    section = read_manifest(manifest.directory).data["confidence"]
    assert section["stats"]["queries"] == 40 and section["stats"]["unknown_queries"] == 10
    assert section["stats"]["target_precision"] == 0.99 and 0.0 < section["threshold"] <= 1.0
    assert manifest.data["gate"]["training"]["queries"] == 30  # the gate learns from known items only
    engine = local_engine(root)
    outcomes = run_queries(engine.identify, queries, RerankPolicy.AUTO, top_k=5)
    figures = summarise(outcomes, set(items))["open_set"]
    assert figures["unknown_queries"] == 10 and figures["auroc_known_vs_unknown"] > 0.8
    if figures["identified_precision"] is not None:  # on its own calibration queries
        assert figures["identified_precision"] >= 0.9
