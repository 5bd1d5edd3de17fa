import csv
import hashlib
import json

import pytest

import roboeye_cli.main as cli
from indexer.build import build_bundle
from indexer.csv_files import (
    LabelledQuery,
    first_share_per_item,
    read_catalog_csv,
    read_queries_csv,
    seeded_sample,
)
from indexer.demo import DemoConfig, generate_demo
from indexer.evaluate import local_engine, request_for
from roboeye.answers import RerankPolicy
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.bundle import POINTER, STAGED, read_manifest, versions


def _digest(folder):
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_demo_generator_is_seeded_and_labelled(tmp_path):
    config = DemoConfig(items=4, train_queries_per_item=1, test_queries_per_item=1, seed=3)
    counts = generate_demo(tmp_path / "a", config)
    generate_demo(tmp_path / "b", config)
    assert counts == {"items": 4, "references": 12, "train": 4, "test": 4}
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    generate_demo(
        tmp_path / "c", DemoConfig(items=4, train_queries_per_item=1, test_queries_per_item=1, seed=4)
    )
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")
    catalog = read_catalog_csv(tmp_path / "a" / "catalog.csv")
    assert {row.item_id for row in catalog} == {f"SKU-{i:04d}" for i in range(4)}
    assert all(row.image.is_file() for row in catalog)
    queries = read_queries_csv(tmp_path / "a" / "queries_test.csv")
    assert all(q.images[0].suffix == ".jpg" for q in queries)


@pytest.mark.parametrize(
    "content, message",
    [
        ("item,image\na,b.png\n", "header lacks column(s) ['item_id']"),
        ("item_id,image\n", "has a header but no rows"),
        ("item_id,image\na,\n", ":2: empty image"),
        ("item_id,image\na,missing.png\n", ":2: cannot read"),
    ],
)
def test_index_build_reports_bad_catalogs(tmp_path, capsys, content, message):
    (tmp_path / "catalog.csv").write_text(content)
    code = cli.main(
        ["index", "build", "--catalog", str(tmp_path / "catalog.csv"), "--out", str(tmp_path / "out")]
    )
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "CURRENT").exists()


@pytest.mark.parametrize(
    "command, message",
    [
        (["index", "build", "--pool-size", "0"], "the pool size (K) must be at least 1, got 0"),
        (["index", "build", "--pool-size", "-2"], "the pool size (K) must be at least 1, got -2"),
        (["index", "build", "--fusion-weight", "7"], "the linear fusion weight must be in [0, 1], got 7.0"),
        (["gate", "train", "--target-precision", "1.5"], "the target precision must be in (0, 1], got 1.5"),
        (["gate", "train", "--expected-unknown-share", "2"], "the expected unknown share must be in (0, 1)"),
    ],
)
def test_out_of_range_settings_are_refused_before_any_image_is_read(tmp_path, capsys, command, message):
    rows, out = str(tmp_path / "rows.csv"), str(tmp_path / "out")
    (tmp_path / "rows.csv").write_text("query_id,item_id,image\nq,a,missing.png\n")  # read: ":2: cannot read"
    inputs = {"index": ["--catalog", rows, "--out", out], "gate": ["--bundle", out, "--queries", rows]}
    assert cli.main([*command, *inputs[command[0]]]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_csv_inputs_may_open_with_a_byte_order_mark_and_must_be_utf8(tmp_path, capsys):
    catalog = tmp_path / "catalog.csv"
    catalog.write_bytes("item_id,image,title\na,b.png,Crème\n".encode("utf-8-sig"))  # as Excel saves it
    [row] = read_catalog_csv(catalog)
    assert (row.item_id, row.text) == ("a", ["Crème"])
    catalog.write_bytes("item_id,image,title\na,b.png,Crème\n".encode("latin-1"))
    assert cli.main(["index", "build", "--catalog", str(catalog), "--out", str(tmp_path / "out")]) == 2
    assert f"{catalog}: not UTF-8 text" in capsys.readouterr().err


def test_queries_with_conflicting_labels_are_refused(tmp_path):
    (tmp_path / "q.csv").write_text("query_id,item_id,image\nq1,a,x.jpg\nq1,b,y.jpg\n")
    with pytest.raises(ValueError, match="rows for items 'a' and 'b'"):
        read_queries_csv(tmp_path / "q.csv")


def test_training_share_cuts_each_item_in_file_order():
    queries = [LabelledQuery(f"q{i}", item, []) for i, item in enumerate("aaaabbbc")]
    assert [q.query_id for q in first_share_per_item(queries, 0.5)] == ["q0", "q1", "q4", "q5", "q7"]
    # one query of c: kept (at least one); 3 of b at 0.9: 2 (all but one are left for the gate)
    assert [q.query_id for q in first_share_per_item(queries, 0.9)] == ["q0", "q1", "q2", "q4", "q5", "q7"]
    assert len(first_share_per_item(queries, 1.0)) == 8
    with pytest.raises(ValueError, match="must be in"):
        first_share_per_item(queries, 0.0)


def test_seeded_sample_keeps_file_order_and_repeats_with_its_seed():
    queries = [LabelledQuery(f"q{i}", "a", []) for i in range(20)]
    picked = [q.query_id for q in seeded_sample(queries, 5, seed=3)]
    assert len(set(picked)) == 5 and picked == sorted(picked, key=lambda q: int(q[1:]))
    assert picked == [q.query_id for q in seeded_sample(queries, 5, seed=3)]
    assert picked != [q.query_id for q in seeded_sample(queries, 5, seed=4)]
    assert seeded_sample(queries, None, 0) == queries and seeded_sample(queries, 50, 0) == queries


def test_multi_view_rows_group_in_order(tmp_path):
    (tmp_path / "q.csv").write_text("query_id,item_id,image\nq1,a,1.jpg\nq2,b,3.jpg\nq1,a,2.jpg\n")
    queries = read_queries_csv(tmp_path / "q.csv")
    assert [q.query_id for q in queries] == ["q1", "q2"]
    assert [p.name for p in queries[0].images] == ["1.jpg", "2.jpg"]


@pytest.mark.parametrize("mode", [["--policy", "never"], ["--ablation"]])
def test_eval_names_the_query_and_file_of_a_photo_it_cannot_decode(coil_root, capsys, tmp_path, mode):
    (tmp_path / "torn.jpg").write_bytes(b"\xff\xd8\xff\xe0 cut off")
    (tmp_path / "q.csv").write_text("query_id,item_id,image\nshelf-7,a,torn.jpg\n")
    run = ["eval", "--bundle", str(coil_root), "--queries", str(tmp_path / "q.csv"), *mode]
    assert cli.main(run) == 2
    assert "query shelf-7 (torn.jpg): view 1 has an unreadable header" in capsys.readouterr().err


def test_eval_json_on_the_coil_bundle_and_every_answer_on_file(coil_root, coil_protocol, capsys, tmp_path):
    answers = tmp_path / "answers.csv"
    run = ["eval", "--bundle", str(coil_root), "--queries", str(coil_protocol[2]), "--policy", "never"]
    assert cli.main([*run, "--json", "--answers", str(answers)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["queries"] == 24 and summary["fire_rate"] == 0.0
    assert 0.7 <= summary["recall@1"] <= summary["recall@2"] <= summary["recall@3"] <= 1.0
    assert summary["recall@1"] <= summary["ceiling_recall@K"] <= 1.0
    with open(answers, newline="") as handle:
        rows = list(csv.DictReader(handle))
    queries = read_queries_csv(coil_protocol[2])
    assert [r["query_id"] for r in rows] == [q.query_id for q in queries]
    assert [r["true_item"] for r in rows] == [q.item_id for q in queries]
    assert all(r["known"] == "1" and r["fired"] == "0" and r["views"] == "1" for r in rows)
    assert [r["right"] == "1" for r in rows] == [r["item_1"] == r["true_item"] for r in rows]
    assert sum(r["right"] == "1" for r in rows) / len(rows) == pytest.approx(summary["recall@1"])
    top2 = [r["true_item"] in (r["item_1"], r["item_2"]) for r in rows]
    assert sum(top2) / len(rows) == pytest.approx(summary["recall@2"])
    assert all(float(r["score_1"]) >= float(r["score_2"]) >= float(r["score_3"]) for r in rows)
    assert cli.main([*run, "--json", "--shift", "blur1.5", "--answers", str(tmp_path / "blurred.csv")]) == 0
    blurred = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert blurred["shift"] == "blur1.5" and summary["shift"] == "none" and blurred["queries"] == 24
    with open(tmp_path / "blurred.csv", newline="") as handle:
        blurred_rows = list(csv.DictReader(handle))
    assert [r["score_1"] for r in blurred_rows] != [r["score_1"] for r in rows]  # the views were blurred
    assert cli.main([*run, "--shift", "fog"]) == 2
    assert "unknown shift 'fog'" in capsys.readouterr().err
    assert cli.main([*run, "--ablation", "--answers", str(answers)]) == 2
    assert "--views-on-demand, --max-views and --shift are for a policy run" in capsys.readouterr().err


def test_gate_train_fits_the_calibrator_on_the_features_asked_for():
    from roboeye.confidence import ANSWER_FEATURES, RELATIVE_FEATURES
    from roboeye.gate import GateTrainingConfig
    from roboeye_cli.gate import confidence_config, training_config
    from roboeye_cli.main import build_parser

    base = ["gate", "train", "--bundle", "b", "--queries", "q.csv"]
    parse = build_parser().parse_args
    chosen = {
        name: confidence_config(parse([*base, "--calibrator-features", name]))
        for name in ("both", "relative", "all")
    }
    assert confidence_config(parse(base)) == chosen["both"]
    assert (chosen["both"].features, chosen["both"].relative_features) == (ANSWER_FEATURES, RELATIVE_FEATURES)
    assert (chosen["relative"].features, chosen["relative"].relative_features) == (RELATIVE_FEATURES, ())
    assert (chosen["all"].features, chosen["all"].relative_features) == (ANSWER_FEATURES, ())
    assert confidence_config(parse([*base, "--absent-precision", "0.9"])).absent_precision == 0.9
    with pytest.raises(SystemExit):
        parse([*base, "--calibrator-features", "absolute"])
    assert training_config(parse(base)).pool_margins == GateTrainingConfig.pool_margins
    assert training_config(parse([*base, "--pool-margins", "0.1", "0.3"])).pool_margins == (0.1, 0.3)
    assert training_config(parse([*base, "--pool-margins"])).pool_margins == ()  # verify every reference
    with pytest.raises(ValueError, match="pool margins must be numbers >= 0"):
        training_config(parse([*base, "--pool-margins", "-0.1"]))


def test_index_build_learns_from_training_queries_and_the_gate_trains_on_the_rest(
    tmp_path, coil_protocol, capsys
):
    catalog, train, test = coil_protocol
    root = tmp_path / "root"
    options = ["--embedder", "rootsift_vlad", "--embedder-option", "codebook_size=16",
               "--embedder-option", "min_training_photos=8", "--text-reader", "none"]  # fmt: skip
    build = ["index", "build", "--catalog", str(catalog), "--out", str(root), *options]
    assert cli.main([*build, "--train-queries", str(train), "--train-share", "0.5"]) == 0
    fitted = read_manifest(root).content.embedder.fitted_on_queries
    train_ids = {q.query_id for q in read_queries_csv(train)}
    assert len(fitted) == 8 and set(fitted) < train_ids  # the first of each item's two poses
    assert "vlad_learned_whitening.faiss" in read_manifest(root).files

    train_gate = ["gate", "train", "--bundle", str(root), "--queries", str(train)]
    assert cli.main([*train_gate, "--cross-fit-folds", "0", "--pool-margins"]) == 0
    training = read_manifest(root).content.gate.training
    assert training["queries"] == len(train_ids) - 8  # only the queries the embedder never saw
    assert training["cross_fitted_queries"] == 0
    assert training["pool_margins"] == [] and read_manifest(root).content.rerank.pool_margin is None
    assert cli.main(train_gate) == 0  # the 8 it was fitted on get cross-fitted evidence
    training = read_manifest(root).content.gate.training
    assert training["queries"] == len(train_ids) and training["cross_fitted_queries"] == 8
    assert training["config"]["input_kind"] == "profile"
    answer = local_engine(root).identify(request_for(read_queries_csv(test)[0], RerankPolicy.AUTO))
    assert answer.matches and answer.catalog_version == read_manifest(root).version

    everything = ["index", "build", "--catalog", str(catalog), "--out", str(tmp_path / "all"), *options]
    assert cli.main([*everything, "--train-queries", str(train), "--train-share", "1"]) == 0
    train_all = ["gate", "train", "--bundle", str(tmp_path / "all"), "--queries", str(train)]
    assert cli.main([*train_all, "--cross-fit-folds", "0"]) == 2
    assert "all 16 queries were used to fit the embedder" in capsys.readouterr().err
    assert cli.main([*train_all, "--cross-fit-folds", "2"]) == 0
    assert read_manifest(tmp_path / "all").content.gate.training["cross_fitted_queries"] == 16

    class PhotoBlindEmbedder(RootSiftVladEmbedder):  # as the deep backends are
        learns_from_photos = False

    with pytest.raises(ValueError, match="does not learn from training queries"):
        build_bundle(
            catalog,
            tmp_path / "x",
            PhotoBlindEmbedder(),
            SiftRansacScorer(),
            training_queries=read_queries_csv(train),
        )


def test_a_reindex_stages_the_build_and_the_gate_and_publishes_once(tmp_path, coil_protocol, capsys):
    catalog, train, _ = coil_protocol
    root = tmp_path / "root"
    build = ["index", "build", "--catalog", str(catalog), "--out", str(root), "--stage"]
    build += ["--text-reader", "none"]
    assert cli.main([*build, "--embedder", "rootsift_vlad", "--embedder-option", "codebook_size=16"]) == 0
    assert not (root / POINTER).exists()
    gate = ["gate", "train", "--bundle", str(root / STAGED), "--queries", str(train), "--stage"]
    assert cli.main(gate) == 0 and not (root / POINTER).exists()
    staged = read_manifest(root / STAGED)
    capsys.readouterr()
    assert cli.main(["bundle", "promote", str(root), "--keep", "2"]) == 0
    assert capsys.readouterr().out == f"published {staged.version} in {root}\n"
    assert read_manifest(root).content == staged.content and versions(root) == [staged.version]
    assert cli.main(["bundle", "promote", str(root)]) == 2
    assert capsys.readouterr().err == f"roboeye: error: {root / STAGED} does not exist: nothing is staged " \
        "(index build --stage)\n"  # fmt: skip


@pytest.mark.parametrize("service, module", [("rerank", "geometric_rerank"), ("embed-gate", "embed_gate")])
def test_serve_sets_torch_threads_before_the_service_starts(monkeypatch, tmp_path, service, module):
    import torch

    seen = []
    monkeypatch.setattr(f"services.{module}.server.serve", lambda *_: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    args = ["serve", service, "--bundle", str(tmp_path), "--port", "0"]
    args += ["--reranker", "127.0.0.1:1"] if service == "embed-gate" else []
    try:
        assert cli.main([*args, "--torch-threads", "3"]) == 0 and seen == [3]
        assert cli.main(args) == 0 and seen == [3, 1]  # one a call by default
        assert cli.main([*args, "--torch-threads", "0"]) == 2
    finally:
        torch.set_num_threads(before)
