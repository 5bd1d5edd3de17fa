"""Calibration: stage one's part weights, the learned re-scorer, when evidence cannot teach, the fallback."""

from dataclasses import replace

import numpy as np
import pytest

from indexer.build import build_bundle, load_catalog_images
from indexer.calibration import (
    cannot_teach,
    choose_part_weights,
    fit_logistic,
    reweight_catalog,
    top1_hits,
    two_d_rankings,
)
from indexer.csv_files import read_queries_csv
from indexer.evidence import collect_evidence, embed_queries, ranking
from indexer.gate_train import train_and_publish
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.backends.rootsift_vlad import VladConfig
from roboeye.bundle import read_manifest
from roboeye.gate import GATE_FILE, GateTrainingConfig, MarginRule
from roboeye.identify import IdentifyCatalog
from roboeye.ranking import Fusion
from roboeye.rerank import RerankCatalog


def test_reweighting_equals_embedding_with_the_other_colour_weight(coil_protocol):
    _, _, _, images = load_catalog_images(coil_protocol[0])
    embedder = RootSiftVladEmbedder()
    embedder.fit(images)
    assert embedder.part_weights() == {"colour_weight": (0.5, VladConfig().colour_weight_candidates)}
    other, convert = embedder.reweighted({"colour_weight": 0.1})
    direct = RootSiftVladEmbedder(replace(embedder.cfg, colour_weight=0.1))
    direct.centroids, direct.pca = embedder.centroids, embedder.pca
    # a rescaling of unit parts against a re-embedding: float32 rounding of unit rows (measured 6e-8)
    np.testing.assert_allclose(convert(embedder.embed(images[:3])), direct.embed(images[:3]), atol=1e-5)
    multi_view = embedder.embed_views(images[:2])  # a fused query converts like a single vector
    np.testing.assert_allclose(convert(multi_view)[0], direct.embed_views(images[:2]), atol=1e-5)
    assert other.config()["colour_weight"] == 0.1
    assert other.part_weights() == {"colour_weight": (0.1, VladConfig().colour_weight_candidates)}
    with pytest.raises(ValueError, match="cannot re-weight"):
        embedder.reweighted({"codebook_size": 2})
    gone, _ = embedder.reweighted({"colour_weight": 0.0})
    assert gone.part_weights() == {}  # the colour part is lost: nothing left to re-weight


def test_logistic_fit_separates_and_keeps_the_bias_free():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 2))
    y = (x[:, 0] + 0.2 * rng.normal(size=400) > 1.0).astype(float)
    w = fit_logistic(x, y, l2=0.1)
    assert w[0] > 2.0 and abs(w[1]) < 0.5 and w[2] < -2.0  # feature 0 decides, the threshold sits near 1


@pytest.fixture(scope="module")
def fresh_root(tmp_path_factory, coil_protocol):
    root = tmp_path_factory.mktemp("calibrated")
    build_bundle(coil_protocol[0], root, RootSiftVladEmbedder(), SiftRansacScorer(), progress=lambda _: None)
    return root


def test_part_weights_are_chosen_by_2d_recall(fresh_root, coil_protocol):
    catalog = IdentifyCatalog.load(fresh_root)
    embedded = embed_queries(catalog, read_queries_csv(coil_protocol[2]))
    best, grid, chosen_catalog, chosen_queries = choose_part_weights(catalog, embedded)
    truths = [e.query.item_id for e in embedded]
    assert [c.weights["colour_weight"] for c in grid] == list(VladConfig().colour_weight_candidates)
    assert best.recall_at_1 == max(c.recall_at_1 for c in grid)
    ranked = two_d_rankings(chosen_catalog, chosen_queries)
    recall = np.mean([r[0] == t for r, t in zip(ranked, truths, strict=True)])
    assert recall == pytest.approx(best.recall_at_1)
    assert chosen_catalog.embedder.config()["colour_weight"] == best.weights["colour_weight"]


def test_evidence_that_cannot_teach_publishes_the_margin_rule(fresh_root, coil_protocol):
    manifest = train_and_publish(
        fresh_root, read_queries_csv(coil_protocol[1]), GateTrainingConfig(), progress=lambda _: None
    )
    gate = manifest.content.gate
    assert GATE_FILE not in manifest.files and gate.kind == "margin_rule" and gate.threshold is None
    assert gate.stats["reason"]  # says why: too few queries change (16 in all)
    catalog = IdentifyCatalog.load(manifest.directory)
    assert isinstance(catalog.gate, MarginRule)
    assert catalog.gate.max_margin == gate.max_margin
    # the chosen colour weight is the published one, with the index re-weighted to match
    chosen = gate.training["part_weights"]["chosen"]["colour_weight"]
    assert manifest.content.embedder.config["colour_weight"] == chosen
    parent = IdentifyCatalog.load(fresh_root / gate.parent)
    expected, _ = reweight_catalog(parent, {"colour_weight": chosen})
    probe = expected.index.index.reconstruct(0)
    np.testing.assert_allclose(catalog.index.index.reconstruct(0), probe, atol=1e-6)  # same conversion: 0
    assert read_manifest(fresh_root).version == manifest.version


def test_cannot_teach_names_its_reason(coil_root, coil_protocol):
    catalog = IdentifyCatalog.load(coil_root)
    queries = read_queries_csv(coil_protocol[2])[:6]
    evidence = collect_evidence(catalog, RerankCatalog.load(coil_root), queries)
    items = catalog.index.item_of_reference
    hit_2d = top1_hits(evidence, items)
    assert hit_2d.tolist() == [ranking(e, items)[:1] == [e.truth] for e in evidence]
    hit_after = top1_hits(evidence, items, 4, Fusion(weight=0.5))
    too_easy, reason = cannot_teach(hit_2d, hit_after, max_recall=float(hit_2d.mean()), min_changed=0)
    assert too_easy and reason.startswith("2D Recall@1")
    too_easy, reason = cannot_teach(hit_2d, hit_after, max_recall=1.01, min_changed=7)
    assert not too_easy and "only" in reason and "of 6 queries" in reason
    assert cannot_teach(hit_2d, hit_after, max_recall=1.01, min_changed=0) == (False, "")
