"""Calibration: stage one's part weights, the learned re-scorer, when evidence cannot teach, the fallback."""

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest

import roboeye_cli.main as cli
from indexer.build import build_bundle, load_catalog_images
from indexer.calibration import (
    cannot_teach,
    choose_among_part_weights,
    choose_part_weights,
    fit_logistic,
    reweight_catalog,
    top1_hits,
    two_d_rankings,
)
from indexer.csv_files import read_queries_csv
from indexer.evidence import collect_evidence, embed_queries, ranking
from indexer.gate_train import publish_with_gate, train_and_publish
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.backends.cnn_embedder import CnnConfig, CnnEmbedder
from roboeye.backends.cnn_vlad import DEFAULT_CANDIDATES, CnnVladEmbedder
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
    search, chosen_catalog, chosen_queries = choose_part_weights(catalog, embedded)
    truths = [e.query.item_id for e in embedded]
    assert [c.weights["colour_weight"] for c in search.grid] == list(VladConfig().colour_weight_candidates)
    best = search.chosen
    assert best.recall_at_1 == max(c.recall_at_1 for c in search.grid)
    assert search.stated == {"colour_weight": 0.5}
    assert not search.beyond_chance or best.weights != search.stated
    ranked = two_d_rankings(chosen_catalog, chosen_queries)
    recall = np.mean([r[0] == t for r, t in zip(ranked, truths, strict=True)])
    assert recall == pytest.approx(best.recall_at_1)
    assert chosen_catalog.embedder.config()["colour_weight"] == best.weights["colour_weight"]


def test_part_weights_are_the_grids_best_then_by_mrr_then_the_stated_ones():
    truths = [f"item{q}" for q in range(12)]

    def rankings(right: int, wrong_at: int = 3) -> list[list[str]]:
        """The first ``right`` queries' truth first, the others' at rank ``wrong_at``."""
        return [[t] if q < right else ["x", "y"][: wrong_at - 1] + [t] for q, t in enumerate(truths)]

    current = {"w": 0.5}
    same = ({"w": 0.25}, rankings(6))  # the stated weights' answers exactly
    tie = ({"w": 0.1}, rankings(6, wrong_at=2))  # as many right, a better MRR
    search = choose_among_part_weights([same, (current, rankings(6))], truths, current)
    assert search.chosen.weights == current and not search.beyond_chance  # a full tie: the stated ones
    search = choose_among_part_weights([same, (current, rankings(6)), tie], truths, current)
    assert search.chosen.weights == {"w": 0.1} and not search.beyond_chance
    assert [c.weights for c in search.grid] == [{"w": 0.25}, current, {"w": 0.1}]
    assert search.grid[2].mrr > search.grid[1].mrr
    noise = ({"w": 0.75}, rankings(8))  # 2 more right, none fewer: the best, though within chance
    search = choose_among_part_weights([tie, (current, rankings(6)), noise], truths, current)
    assert search.chosen.weights == {"w": 0.75} and search.chosen.recall_at_1 == 8 / 12
    assert not search.beyond_chance and search.stated == current
    clear = ({"w": 1.0}, rankings(10))  # 4 more right, none fewer: beyond chance (one-sided 5%)
    search = choose_among_part_weights([tie, (current, rankings(6)), noise, clear], truths, current)
    assert search.chosen.weights == {"w": 1.0} and search.beyond_chance


@pytest.fixture(scope="module")
def cnn_vlad_root(tmp_path_factory, coil_protocol):
    """A catalog-only ``cnn_vlad`` root over the coil subset (two part weights to search), and its
    first version's directory."""
    root = tmp_path_factory.mktemp("cnn_vlad")
    embedder = CnnVladEmbedder(CnnEmbedder(CnnConfig(img_size=96)), RootSiftVladEmbedder())
    built = build_bundle(coil_protocol[0], root, embedder, SiftRansacScorer(), progress=lambda _: None)
    return root, built.directory


def test_stage_one_is_chosen_on_the_grid_of_both_weights_and_the_ablation_shows_it(
    cnn_vlad_root, coil_protocol, capsys
):
    root, first = cnn_vlad_root
    lines = []
    manifest = train_and_publish(
        root, read_queries_csv(coil_protocol[2]), GateTrainingConfig(), progress=lines.append
    )
    record = manifest.content.gate.training["part_weights"]
    colours = VladConfig().colour_weight_candidates
    product = [  # at cnn_weight 1 the colour weight is moot: one point, not one per colour
        {"cnn_weight": w, "colour_weight": c}
        for w, c in itertools.product(DEFAULT_CANDIDATES, colours)
        if w < 1.0 or c == min(colours)
    ]
    assert [c["weights"] for c in record["grid"]] == product  # 0 and 1 (each part alone) included
    assert len(product) == len(colours) * (len(DEFAULT_CANDIDATES) - 1) + 1
    assert record["stated"] == {"cnn_weight": 0.5, "colour_weight": 0.5}
    best = max(c["recall_at_1"] for c in record["grid"])
    assert [c["recall_at_1"] for c in record["grid"] if c["weights"] == record["chosen"]] == [best]
    assert isinstance(record["beyond_chance"], bool)
    assert not record["beyond_chance"] or record["chosen"] != record["stated"]
    assert any(line.startswith("stage one: ") and "per grid point" in line for line in lines)
    config = manifest.content.embedder.config  # the published embedder is the chosen one
    assert config["cnn_weight"] == record["chosen"]["cnn_weight"]
    assert config["vlad"]["colour_weight"] == record["chosen"]["colour_weight"]

    # the ablation of the version calibrated from: a row per grid point, on the queries it is given
    run = ["eval", "--bundle", str(first), "--queries", str(coil_protocol[2]), "--ablation", "--json"]
    assert cli.main(run) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"]
    grid_rows = [r["row"] for r in rows if r["row"].startswith("2D only, cnn_weight=")]
    assert len(grid_rows) == len(product) and "2D only, cnn_weight=0, colour_weight=0.25" in grid_rows


@pytest.mark.parametrize("end", [0.0, 1.0])
def test_a_chosen_end_point_publishes_and_loads_as_a_final_embedder(
    cnn_vlad_root, coil_protocol, monkeypatch, end
):
    parent = IdentifyCatalog.load(cnn_vlad_root[1])
    chosen, convert = reweight_catalog(parent, {"cnn_weight": end})
    manifest = publish_with_gate(parent.manifest, MarginRule(0.1, {}), {}, catalog=chosen, staged=True)
    loaded = IdentifyCatalog.load(manifest.directory)
    assert loaded.embedder.cnn_weight == end and loaded.embedder.part_weights() == {}
    np.testing.assert_allclose(
        loaded.index.index.reconstruct(3), chosen.index.index.reconstruct(3), atol=1e-6
    )
    [query] = read_queries_csv(coil_protocol[2])[:1]
    [before] = embed_queries(parent, [query])

    def not_run(*_):
        raise AssertionError("the part at weight 0 was computed")

    skipped = (loaded.embedder.cnn, "embed") if end == 0.0 else (loaded.embedder.vlad, "embed_with_features")
    monkeypatch.setattr(*skipped, not_run)
    [after] = embed_queries(loaded, [query])
    # the query scaled from 0.5 against embedded at the end point: float32 rounding (bound 1e-5)
    np.testing.assert_allclose(after.embedding, convert(before.embedding)[0], atol=1e-5)
    assert two_d_rankings(loaded, [after]) == two_d_rankings(
        chosen, [replace(before, embedding=after.embedding)]
    )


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
