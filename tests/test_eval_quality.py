"""Evaluation: metrics, label rules, threshold choice, containers, the ablation table and the report."""

import re
from dataclasses import replace

import numpy as np
import pytest

from indexer.ablation import ablation_table, markdown_table
from indexer.calibration import RerankChoice, budgeted_share, choose_pool_margin, choose_rerank_settings
from indexer.csv_files import LabelledQuery, read_queries_csv
from indexer.evaluate import (
    beats,
    container_galleries,
    local_engine,
    mean_reciprocal_rank,
    open_set_figures,
    open_set_markdown,
    precision_recall,
    random_galleries,
    read_containers_csv,
    recall_at_k,
    request_for,
    run_queries,
    summarise,
)
from indexer.evidence import QueryEvidence, collect_evidence, ranking, verified_pairs, with_pool_margin
from indexer.gate_train import RerankSettings, choose_margin, label_evidence
from roboeye.answers import Ambiguity, RerankPolicy, Verdict
from roboeye.bundle import read_manifest
from roboeye.errors import BundleError
from roboeye.gate import GateTrainingConfig, choose_threshold, topk_label, topk_score, train_gate
from roboeye.identify import StageOne
from roboeye.ranking import Fusion, rank_items
from roboeye.rerank import RerankCatalog

# ---------------------------------------------------------------- metrics and labels, by hand

RANKINGS = [["a", "b", "c"], ["b", "a", "c"], ["c", "b", "a"], ["x", "y", "z"]]
TRUTHS = ["a", "a", "a", "a"]  # true item at rank 1, 2, 3, absent


def test_recall_and_mrr_on_a_hand_computed_case():
    assert recall_at_k(RANKINGS, TRUTHS, 1) == pytest.approx(1 / 4)
    assert recall_at_k(RANKINGS, TRUTHS, 2) == pytest.approx(2 / 4)
    assert recall_at_k(RANKINGS, TRUTHS, 3) == pytest.approx(3 / 4)
    assert mean_reciprocal_rank(RANKINGS, TRUTHS) == pytest.approx((1 + 1 / 2 + 1 / 3 + 0) / 4)
    with pytest.raises(ValueError, match="matching non-empty"):
        recall_at_k(RANKINGS, TRUTHS[:2], 1)


def test_precision_recall_of_gate_decisions():
    fired = [True, True, False, False, True]
    helps = [True, False, True, False, True]
    assert precision_recall(fired, helps) == pytest.approx((2 / 3, 2 / 3))
    assert precision_recall([False, False], [True, False]) == (0.0, 0.0)


@pytest.mark.parametrize(
    "ranked, score",
    [(["a", "b"], 1.0), (["b", "a"], 0.5), (["b", "c", "a"], 0.2), (["b", "c", "d", "a"], 0.0)],
)
def test_topk_score(ranked, score):
    assert topk_score(ranked, "a") == pytest.approx(score)


@pytest.mark.parametrize(
    "before, after, label",
    [
        (["b", "a"], ["a", "b"], 1),  # 0.5 -> 1.0
        (["a", "b"], ["b", "a"], 0),  # worse
        (["b", "c", "d", "a"], ["b", "c", "a", "d"], 1),  # 0 -> 0.2
        (
            ["b", "c", "d", "e", "a"],
            ["b", "c", "d", "a", "e"],
            0,
        ),  # rank 5 -> 4: MRR gains, this rule does not
        (["a", "b"], ["a", "b"], 0),  # unchanged
    ],
)
def test_topk_label_rule(before, after, label):
    assert topk_label(before, after, "a") == label


def test_threshold_maximises_recall_within_the_fire_budget():
    p = np.array([0.9, 0.8, 0.7, 0.2, 0.1])
    never = np.array([0, 0, 1, 1, 1])
    always = np.array([1, 1, 0, 1, 1])  # re-ranking fixes the two most confident, breaks the third
    threshold, figures = choose_threshold(p, never, always, max_fire_rate=0.5)
    assert threshold == pytest.approx(0.8)
    assert figures["recall@1"] == pytest.approx(1.0) and figures["fire_rate"] == pytest.approx(0.4)
    threshold, figures = choose_threshold(p, never, always, max_fire_rate=0.2)  # only one may fire
    assert threshold == pytest.approx(0.9) and figures["recall@1"] == pytest.approx(0.8)
    threshold, _ = choose_threshold(p, always, never, max_fire_rate=1.0)  # re-ranking only hurts: never fire
    assert threshold > 1.0


def test_gate_training_holds_out_stops_early_and_picks_a_threshold():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(200, 8)).astype(np.float32)
    helps = features[:, 0] > 0.5
    never = (~helps).astype(np.int64)  # where re-ranking helps, 2D was wrong and re-ranking is right
    always = np.ones(200, np.int64)
    always[~helps & (features[:, 1] > 0)] = 0  # and it breaks some of the others
    config = GateTrainingConfig(epochs=200, patience=5, max_fire_rate=0.5)
    gate = train_gate(features, helps.astype(np.int64), config, (never, always))
    stats = gate.stats
    assert stats["held_out"] == 50 and stats["epochs_run"] < 200
    assert stats["threshold_selection"]["on"] == "held_out"
    assert stats["threshold_selection"]["fire_rate"] <= 0.5
    assert stats["threshold_selection"]["recall@1"] >= max(
        stats["threshold_selection"]["recall@1_never"], stats["threshold_selection"]["recall@1_always"]
    )


# ---------------------------------------------------------------- containers


def _queries(*items):
    return [LabelledQuery(f"q{i}", item, [], container_id=f"c{i % 2}") for i, item in enumerate(items)]


def test_random_containers_hold_the_true_item_and_are_seeded():
    catalog = [f"item{i}" for i in range(20)]
    queries = _queries("item3", "item7", "item3")
    galleries = random_galleries(queries, catalog, 5, seed=1)
    for q in queries:
        assert len(galleries[q.query_id]) == 5 == len(set(galleries[q.query_id]))
        assert q.item_id in galleries[q.query_id] and set(galleries[q.query_id]) <= set(catalog)
    assert galleries == random_galleries(queries, catalog, 5, seed=1)
    assert galleries != random_galleries(queries, catalog, 5, seed=2)
    with pytest.raises(ValueError, match=r"must be in \[1, 20\]"):
        random_galleries(queries, catalog, 21, seed=0)


def test_container_csv_restricts_each_query(tmp_path):
    path = tmp_path / "containers.csv"
    path.write_text("container_id,item_id\nc0,a\nc0,b\nc1,b\nc1,c\nc1,c\n")
    containers = read_containers_csv(path)
    assert containers == {"c0": ["a", "b"], "c1": ["b", "c"]}
    assert container_galleries(_queries("a", "c"), containers) == {"q0": ["a", "b"], "q1": ["b", "c"]}
    with pytest.raises(ValueError, match="does not hold its item 'c'"):
        container_galleries(_queries("c"), containers)
    with pytest.raises(ValueError, match="has no container_id"):
        container_galleries([LabelledQuery("q", "a", [])], containers)


def test_container_csv_may_open_with_a_byte_order_mark(tmp_path):
    path = tmp_path / "containers.csv"
    path.write_bytes("container_id,item_id\nc0,a\n".encode("utf-8-sig"))
    assert read_containers_csv(path) == {"c0": ["a"]}
    path.write_text("container_id,item_id\nc0,\n")
    with pytest.raises(ValueError, match="containers.csv:2: empty item_id"):
        read_containers_csv(path)


# ---------------------------------------------------------------- the ablation


HALF = Fusion("linear", weight=0.5)


def _evidence(item_of_reference, scores, geo, truth):
    ids = np.argsort(-np.asarray(scores), kind="stable")
    ref_scores = np.asarray(scores, np.float32)[ids]
    stage = StageOne(np.zeros(2, np.float32), ref_scores, ids, rank_items(ref_scores, ids, item_of_reference))
    return QueryEvidence(
        LabelledQuery("q", truth, []), stage, np.asarray(geo, np.float32)[ids], True, 0.9,
        0.1, 0.01, 0.001, 0.05, 0.02,
    )  # fmt: skip


def test_fused_ranking_by_hand():
    items = np.array(["a", "a", "b", "c"], dtype=object)  # item a has two references
    ev = _evidence(items, [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2], truth="b")
    assert ranking(ev, items) == ["a", "b", "c"]
    # top 2 refs (a#0, b) get geo: a = max(0.45, 0.05) , b = 0.85, c = 0.35 (no geo)
    assert ranking(ev, items, pool=2, fusion=HALF) == ["b", "a", "c"]
    # geometric order inside the pool of 3 refs: b 0.9, c 0.2, a 0.0 (its second ref is outside)
    assert ranking(ev, items, pool=3) == ["b", "c", "a"]
    # whole gallery: a's second reference has geo 1.0
    assert ranking(ev, items, pool=4) == ["a", "b", "c"]
    # reciprocal ranks, k=10: b 1/12 + 1/11, a 1/11 + 1/13, c 1/13 + 1/12
    assert ranking(ev, items, pool=3, fusion=Fusion("rrf")) == ["b", "a", "c"]
    table = ablation_table([ev], items, HALF, bundle_pool=2, pool_sizes=(2, 4))
    rows = {r.name: r for r in table.rows}
    assert rows["2D only"].recall[0] == 0.0 and rows["2D only"].mrr == pytest.approx(0.5)
    gated = rows["gated, top 2 fused w=0.5"]
    assert gated.recall[0] == 1.0 and gated.fire_rate == 1.0 and gated.gate_precision == 1.0
    assert rows["always re-rank top 2, fused w=0.5"].ceiling == 1.0
    # pool of 2: a 1/11 + 1/12 ties b 1/12 + 1/11, and ties keep the 2D order
    assert rows["always re-rank top 2, rrf k=10"].recall[0] == 0.0
    # against 2D: gating made this query right, a single query is not beyond chance, six are
    assert rows["2D only"].vs_2d is None and (gated.vs_2d, gated.vs_2d_verdict) == ((1, 0), "")
    six = {r.name: r for r in ablation_table([ev] * 6, items, HALF, bundle_pool=2, pool_sizes=(2,)).rows}
    assert (six["gated, top 2 fused w=0.5"].vs_2d, six["gated, top 2 fused w=0.5"].vs_2d_verdict) == (
        (6, 0),
        "better",
    )
    assert six["always re-rank top 2, rrf k=10"].vs_2d == (0, 0)
    wants_a = _evidence(items, [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2], truth="a")
    broke = {
        r.name: r for r in ablation_table([wants_a] * 6, items, HALF, bundle_pool=2, pool_sizes=(2,)).rows
    }
    assert (broke["gated, top 2 fused w=0.5"].vs_2d, broke["gated, top 2 fused w=0.5"].vs_2d_verdict) == (
        (0, 6),
        "worse",
    )
    assert "| +6 -0, better |" in markdown_table(ablation_table([ev] * 6, items, HALF, 2, (2,)))


def test_learned_fusion_scores_pool_items_by_their_features():
    items = np.array(["a", "b", "c"], dtype=object)
    ev = _evidence(items, [0.9, 0.8, 0.7], [0.1, 0.9, 0.5], truth="b")
    # a re-scorer that only trusts the geometric score (coefficient 10 on it, bias -5)
    trusts_geometry = Fusion("learned", coefficients=(0.0, 0.0, 0.0, 10.0, 0.0, -5.0))
    fused = rank_items(ev.ref_scores, ev.ref_ids, items, ev.geo[:2], trusts_geometry)
    assert [i.item_id for i in fused] == ["b", "a", "c"]  # c is outside the pool of 2
    assert fused[0].score == pytest.approx(1 / (1 + np.exp(-4.0))) and fused[2].score == 0.0
    with pytest.raises(ValueError, match="needs 6 coefficients"):
        Fusion("learned", coefficients=(1.0,))
    with pytest.raises(BundleError, match="unknown fusion kind 'max'; known: linear, rrf, learned"):
        Fusion.from_dict({"kind": "max"})


def test_rerank_settings_are_chosen_by_always_recall_then_mrr_then_smaller_pool():
    items = np.array(["a", "a", "b", "c"], dtype=object)
    scores, geo = [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2]
    wants_b, wants_a = _evidence(items, scores, geo, truth="b"), _evidence(items, scores, geo, truth="a")
    # the whole-gallery geometric order puts a first (its second reference has geo 1.0), and so
    # does RRF over a pool of 2 (a tie, kept in 2D order): the smaller pool wins. The default
    # (K=4, w=0.5) answers b: three queries are beyond chance against it
    search = choose_rerank_settings([wants_a] * 3, items, (2, 4), (0.5, 1.0), (4, HALF))
    best, grid, held = search.choice, search.grid, search.default_held
    assert search.sibling_order is None  # no words read: no text weight to choose
    assert len(grid) == 6  # 2 pool sizes x (2 weights + RRF); too few queries for the learned one
    hits = {(c.pool_size, c.fusion.describe()) for c in grid if c.recall_at_1 == 1.0}
    assert hits == {(4, "geometric order"), (4, "rrf k=10"), (2, "rrf k=10")}
    assert (best.pool_size, best.fusion) == (2, Fusion("rrf")) and not held
    # K=2 (any w) and K=4, w=0.5 all reach 8/9 with the same MRR: the smaller pool wins
    geometric = Fusion("linear", weight=1.0)
    queries = [wants_b] * 8 + [wants_a]
    search = choose_rerank_settings(queries, items, (4, 2), (1.0, 0.5), (4, geometric))
    best, held = search.choice, search.default_held
    assert (best.pool_size, best.fusion) == (2, HALF) and not held
    assert best.recall_at_1 == pytest.approx(8 / 9) and best.mrr == pytest.approx((8 + 0.5) / 9)
    features, labels, (hit_2d, hit_reranked) = label_evidence(
        [wants_b, wants_a], items, best, "mrr", "embedding+margin"
    )
    assert features.shape == (2, 4)  # 2-d embedding + top score and lead
    assert features[0, 2:] == pytest.approx([9.0, 1.0])  # x10: item a 0.9, lead over b 0.1
    assert labels.tolist() == [1, 0] and hit_2d.tolist() == [0, 1] and hit_reranked.tolist() == [1, 0]


def test_a_pool_margin_verifies_only_the_references_near_the_best_and_is_kept_losing_no_query():
    items = np.array(["a", "a", "b", "c"], dtype=object)
    ev = _evidence(items, [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2], truth="b")  # 2D: a 0.9, b, c, a 0.1
    [near] = with_pool_margin([ev], 0.15)  # verifies a 0.9 and b 0.8; c 0.7 keeps geometric score 0
    assert ranking(ev, items, pool=3) == ["b", "c", "a"] and ranking(near, items, pool=3) == ["b", "a", "c"]
    assert (verified_pairs(ev, 3), verified_pairs(near, 3), verified_pairs(near, 1)) == (3, 2, 1)
    read = replace(near, words=[])  # where the words are read, the whole pool is verified
    assert ranking(read, items, pool=3) == ranking(ev, items, pool=3) and verified_pairs(read, 3) == 3
    # K=3, geometric order: b is first unless the margin leaves it unverified (0.05: a alone)
    choice = RerankChoice(3, Fusion("linear", weight=1.0), 1.0, 1.0)
    margin, grid = choose_pool_margin([ev] * 4, items, choice, (0.25, 0.05, 0.15))
    assert margin == 0.15 and [c.margin for c in grid] == [0.05, 0.15, 0.25, None]
    # 0.05 loses the query and leaves b, which 2D ranks second, unverified
    figures = [(c.lost, c.out_of_reach, c.recall_at_1, c.mean_pairs) for c in grid]
    assert figures == [(4, 4, 0, 1), (0, 0, 1, 2), (0, 0, 1, 3), (0, 0, 1, 3)]
    assert choose_pool_margin([ev], items, choice, (0.05,))[0] is None  # each loses one: verify all
    right_in_2d = _evidence(items, [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2], truth="a")
    assert choose_pool_margin([right_in_2d] * 4, items, choice, (0.15,))[0] is None  # no 2D error to judge by
    # gate training keeps the margin that loses none, unless the queries cannot teach a gate
    hits = np.ones(4, bool)
    settings = RerankSettings(choice, [choice], True, None, hits, hits, False, "")
    said = []
    config = GateTrainingConfig(pool_margins=(0.15,))
    chosen, margins = choose_margin([ev] * 4, items, settings, config, said.append)
    assert chosen.choice.pool_margin == 0.15 and [c.margin for c in margins] == [0.15, None]
    assert said == ["pool margin: 0.15 (ALWAYS Recall@1 and references verified per query, by margin: "
                    "0.15 1.000 (2.0), all 1.000 (3.0))"]  # fmt: skip
    too_easy = replace(settings, too_easy=True, reason="2D Recall@1 is 1.000")
    assert choose_margin([ev] * 4, items, too_easy, GateTrainingConfig(), said.append) == (too_easy, [])
    table = ablation_table([ev], items, Fusion("linear", weight=1.0), bundle_pool=3, pool_sizes=(3,),
                           pool_margin=0.05)  # fmt: skip
    rows = {r.name: r for r in table.rows}
    assert rows["always re-rank top 3, geometric order"].recall[0] == 0.0
    assert rows["always re-rank top 3, geometric order, every reference verified"].recall[0] == 1.0


def test_the_default_settings_hold_unless_beaten_beyond_chance():
    assert beats(np.array([1, 1, 1, 0], bool), np.array([0, 0, 0, 0], bool))  # 3 wins, no loss
    assert not beats(np.array([1, 1, 0, 0], bool), np.array([0, 0, 0, 0], bool))  # 2 wins: a coin could
    assert not beats(np.array([1, 1, 1, 1, 1, 0], bool), np.array([0, 0, 0, 0, 1, 1], bool))  # 4 to 1
    assert beats(np.array([1] * 6 + [0], bool), np.array([0] * 6 + [1], bool))  # 6 to 1
    items = np.array(["a", "a", "b", "c"], dtype=object)
    scores, geo = [0.9, 0.1, 0.8, 0.7], [0.0, 1.0, 0.9, 0.2]
    wants_b, wants_a = _evidence(items, scores, geo, truth="b"), _evidence(items, scores, geo, truth="a")
    # K=2 reaches 2/3 and the default (K=4, geometric order) 1/3: 2 wins to 1 loss, within chance
    geometric = Fusion("linear", weight=1.0)
    search = choose_rerank_settings([wants_b, wants_b, wants_a], items, (4, 2), (1.0, 0.5), (4, geometric))
    best, grid, held = search.choice, search.grid, search.default_held
    assert held and (best.pool_size, best.fusion) == (4, geometric)
    assert best.recall_at_1 == pytest.approx(1 / 3)
    assert max(c.recall_at_1 for c in grid) == pytest.approx(2 / 3)
    # a default outside the grid is scored too
    search = choose_rerank_settings([wants_b, wants_b, wants_a], items, (4,), (0.5,), (2, geometric))
    best, grid, held = search.choice, search.grid, search.default_held
    assert held and (best.pool_size, best.fusion) == (2, geometric) and len(grid) == 3


def test_a_fallback_fires_on_fewer_calibration_queries_than_its_budget_the_fewer_there_are():
    assert budgeted_share(0.5, 43) == pytest.approx(0.5 - 1.645 * 0.5 / 43**0.5)
    assert budgeted_share(0.5, 20) < budgeted_share(0.5, 300) < budgeted_share(0.5, 10**6) < 0.5
    assert budgeted_share(0.05, 5) == 0.0 and budgeted_share(1.0, 5) == 1.0 and budgeted_share(0.0, 5) == 0.0
    with pytest.raises(ValueError, match="budget in"):
        budgeted_share(1.5, 10)


def test_gate_training_publishes_the_chosen_pool_and_fusion(coil_root):
    manifest = read_manifest(coil_root)
    training = manifest.content.gate.training
    grid, config = training["rerank_grid"], training["config"]
    assert {c["pool_size"] for c in grid} == set(GateTrainingConfig().pool_sizes)
    best = max(grid, key=lambda c: (c["recall_at_1"], c["mrr"], -c["pool_size"]))
    default = (config["fallback_pool_size"], f"fused w={config['fallback_fusion_weight']:g}")
    expected = default if training["rerank_default_held"] else (best["pool_size"], best["fusion"])
    published = manifest.content.rerank
    assert (published.pool_size, Fusion.from_dict(published.fusion).describe()) == expected
    assert manifest.content.text is None and training["text_sibling_order"] is None  # no words to weigh


@pytest.fixture(scope="module")
def coil_evidence(coil_root, coil_protocol):
    engine = local_engine(coil_root)
    queries = read_queries_csv(coil_protocol[2])[::4]  # 6 of the 24 test queries
    evidence = collect_evidence(engine.catalog, RerankCatalog.load(coil_root), queries)
    return engine, queries, evidence


def test_ablation_rows_match_the_engine(coil_evidence):
    engine, queries, evidence = coil_evidence
    catalog = engine.catalog
    assert all(len(e.geo) == len(e.ref_ids) == 32 for e in evidence)  # small gallery: every pair scored
    table = ablation_table(
        evidence,
        catalog.index.item_of_reference,
        catalog.fusion,
        catalog.pool_size,
        pool_margin=catalog.pool_margin,  # as serving verifies the pool
    )
    k = catalog.pool_size
    expected = {
        RerankPolicy.NEVER: "2D only",
        RerankPolicy.ALWAYS: f"always re-rank top {k}, {catalog.fusion.describe()}",
        RerankPolicy.AUTO: f"gated, top {k} {catalog.fusion.describe()}",
    }
    for policy, name in expected.items():
        for q, ranked in zip(queries, table.rankings[name], strict=True):
            answer = engine.identify(request_for(q, policy, top_k=8))
            assert [m.item_id for m in answer.matches] == ranked[:8], (policy, q.query_id)
    always = summarise(run_queries(engine.identify, queries, RerankPolicy.ALWAYS))
    row = next(r for r in table.rows if r.name == expected[RerankPolicy.ALWAYS])
    assert always["ceiling_recall@K"] == pytest.approx(row.ceiling) and always["recall@1"] == row.recall[0]
    markdown = markdown_table(table, "coil subset")
    assert markdown.count("\n| ") == len(table.rows) + 2  # header, rule, one line per row
    for name in (
        "2D only",
        "geometric only, whole gallery",
        "always re-rank top 64, geometric order",
        "oracle",
    ):
        assert name in markdown
    assert re.search(rf"\| gated, top {k} {catalog.fusion.describe()} \| {k} \| [01]\.\d{{3}} ", markdown)


def test_container_evidence_searches_only_the_container(coil_evidence):
    engine, queries, _ = coil_evidence
    catalog = engine.catalog
    items = sorted(set(catalog.index.item_of_reference))
    galleries = random_galleries(queries[:2], items, 3, seed=0)
    evidence = collect_evidence(
        catalog, RerankCatalog.load(catalog.manifest.directory), queries[:2], galleries=galleries
    )
    for ev in evidence:
        assert {catalog.index.item_of_reference[r] for r in ev.ref_ids} == set(galleries[ev.query.query_id])
        answer = engine.identify(request_for(ev.query, RerankPolicy.NEVER, 3, galleries[ev.query.query_id]))
        assert [m.item_id for m in answer.matches] == ranking(ev, catalog.index.item_of_reference)


def test_report_writes_a_page_and_its_images(coil_evidence, tmp_path):
    from indexer.report import write_report

    engine, _, evidence = coil_evidence
    catalog = engine.catalog
    table = ablation_table(evidence, catalog.index.item_of_reference, catalog.fusion, catalog.pool_size)
    open_set = open_set_figures(
        [Verdict.IDENTIFIED, Verdict.NOT_IN_CATALOG, Verdict.NOT_IN_CATALOG],
        [Ambiguity.UNSPECIFIED] * 3,
        [0.99, 0.4, 0.1],
        [0.99, 0.5, 0.2],
        [True, True, False],
        [True, True, False],
        ["a", "b", "x"],
    )  # fmt: skip
    page = write_report(
        tmp_path / "report",
        catalog,
        RerankCatalog.load(catalog.manifest.directory),
        evidence,
        table,
        "t",
        samples=2,
        open_set=open_set,
    )
    text = page.read_text()
    assert "<td>auroc_interval_90</td><td>1.000-1.000</td>" in text  # an interval, printed as one
    verdicts = "unspecified 0, identified 1, ambiguous 0, not_in_catalog 2"  # as roboeye eval prints them
    assert f"<td>verdicts</td><td>{verdicts}</td>" in text
    assert f"| verdicts | {verdicts} |" in open_set_markdown(open_set)
    images = re.findall(r'src="([^"]+)"', text)
    assert "recall_at_k.png" in images and len(images) == 2 + 2 * 3  # with the risk-coverage plot
    for name in images:
        assert (page.parent / name).stat().st_size > 1000
    assert "<table>" in text and "2D only" in text


def test_coil_multiview_protocol_has_three_views_30_degrees_apart(tmp_path):
    from shared_data import require_datasets

    from indexer.protocols import write_protocol

    counts = write_protocol("coil100_mv", require_datasets(), tmp_path)
    assert counts["catalog"] == 4 * 99 and counts["val"] > 0 and counts["train"] > 0
    for part in ("train", "val"):
        for q in read_queries_csv(tmp_path / f"queries_{part}.csv"):
            poses = [int(p.stem.split("__")[1]) for p in q.images]
            assert len(poses) == 3 and [(p - poses[0]) % 360 for p in poses] == [0, 30, 60]
            assert all(p % 90 for p in poses)  # never a catalog pose


def test_views_on_demand_sends_the_next_view_while_the_answer_says_it_may_settle(tmp_path):
    from indexer.evaluate import ANSWER_COLUMNS, answer_rows
    from roboeye.answers import Identification, Match, StageTimings

    views = []
    for n in range(3):
        (tmp_path / f"v{n}.jpg").write_bytes(bytes([n]))
        views.append(tmp_path / f"v{n}.jpg")
    settled_at = {"a": 2, "b": 9}  # b's item is never settled

    def identify(request):
        item = request.candidate_item_ids[0]
        sent.append(len(request.views))
        sure = len(request.views) >= settled_at[item]
        return Identification(
            [Match(item, 0.9, 0.9, None, 1, "r")], False, None, False, "", "v", StageTimings(),
            np.zeros(0, np.float32), [item], [0.9],
            verdict=Verdict.IDENTIFIED if sure else Verdict.AMBIGUOUS,
            another_view_may_settle=not sure and len(request.views) < 3,
        )  # fmt: skip

    queries = [LabelledQuery("qa", "a", views), LabelledQuery("qb", "b", views)]
    galleries = {"qa": ["a"], "qb": ["b"]}
    sent: list[int] = []
    outcomes = run_queries(identify, queries, RerankPolicy.AUTO, galleries=galleries, views_on_demand=True)
    assert sent == [1, 2, 1, 2, 3] and [o.views_used for o in outcomes] == [2, 3]
    assert [o.answer.verdict for o in outcomes] == [Verdict.IDENTIFIED, Verdict.AMBIGUOUS]
    assert summarise(outcomes)["mean_views_used"] == 2.5
    views_column = ANSWER_COLUMNS.index("views")
    assert [row[views_column] for row in answer_rows(outcomes)] == [2, 3]
    sent.clear()
    fixed = run_queries(identify, queries, RerankPolicy.AUTO, galleries=galleries)
    assert sent == [3, 3] and [o.views_used for o in fixed] == [3, 3]
    sent.clear()
    run_queries(identify, queries, RerankPolicy.AUTO, galleries=galleries, max_views=1)
    assert sent == [1, 1]
    sent.clear()
    run_queries(identify, queries, RerankPolicy.AUTO, galleries=galleries, views_on_demand=True, max_views=2)
    assert sent == [1, 2, 1, 2]
    with pytest.raises(ValueError, match="max_views must be at least 1"):
        run_queries(identify, queries, RerankPolicy.AUTO, max_views=0)
