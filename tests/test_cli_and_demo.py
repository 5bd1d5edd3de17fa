import hashlib
import json

import pytest

from indexer.csv_files import read_catalog_csv, read_queries_csv
from roboeye import cli
from roboeye.demo import DemoConfig, generate_demo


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


def test_queries_with_conflicting_labels_are_refused(tmp_path):
    (tmp_path / "q.csv").write_text("query_id,item_id,image\nq1,a,x.jpg\nq1,b,y.jpg\n")
    with pytest.raises(ValueError, match="rows for items 'a' and 'b'"):
        read_queries_csv(tmp_path / "q.csv")


def test_multi_view_rows_group_in_order(tmp_path):
    (tmp_path / "q.csv").write_text("query_id,item_id,image\nq1,a,1.jpg\nq2,b,3.jpg\nq1,a,2.jpg\n")
    queries = read_queries_csv(tmp_path / "q.csv")
    assert [q.query_id for q in queries] == ["q1", "q2"]
    assert [p.name for p in queries[0].images] == ["1.jpg", "2.jpg"]


def test_eval_json_on_the_coil_bundle(coil_root, coil_protocol, capsys):
    assert (
        cli.main(
            [
                "eval",
                "--bundle",
                str(coil_root),
                "--queries",
                str(coil_protocol[2]),
                "--policy",
                "never",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["queries"] == 24 and summary["fire_rate"] == 0.0
    assert 0.7 <= summary["recall@1"] <= summary["recall@2"] <= summary["recall@3"] <= 1.0
