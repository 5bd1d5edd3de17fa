"""``roboeye protocol --unknown-share``: items left out of the catalog, their queries kept in calib, val."""

import csv

import pytest
from shared_data import require_datasets

from indexer.csv_files import read_catalog_csv, read_queries_csv
from indexer.protocols import unknown_items, write_protocol
from roboeye_cli.main import main as roboeye_main

ITEMS = [f"item-{i:02d}" for i in range(20)]


def test_unknown_items_are_seeded_and_split_between_calib_and_val():
    queried = {"calib": set(ITEMS), "val": set(ITEMS)}
    chosen = unknown_items(ITEMS, queried, 0.2, seed=0)
    assert chosen == unknown_items(list(reversed(ITEMS)), queried, 0.2, seed=0)  # order does not matter
    assert len(chosen["calib"]) == 2 and len(chosen["val"]) == 2
    assert not chosen["calib"] & chosen["val"]  # the val unknowns are ones calibration never saw
    assert chosen != unknown_items(ITEMS, queried, 0.2, seed=1)


def test_unknown_items_prefer_items_with_queries_in_their_split():
    queried = {"calib": {"item-00", "item-01"}, "val": {"item-02", "item-03", "item-04"}}
    chosen = unknown_items(ITEMS, queried, 0.2)
    assert chosen["calib"] == {"item-00", "item-01"} and chosen["val"] <= queried["val"]


def test_a_single_unknown_item_is_in_both_splits_and_bad_shares_are_refused():
    chosen = unknown_items(ITEMS[:5], {}, 0.2)
    assert len(chosen["val"]) == 1 and chosen["calib"] == chosen["val"]
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        unknown_items(ITEMS, {}, 1.0)
    with pytest.raises(ValueError, match="leaves none"):
        unknown_items(ITEMS[:2], {}, 0.1)


def test_coil100_protocol_leaves_items_out_of_the_catalog_and_training(tmp_path):
    datasets = require_datasets()
    counts = write_protocol("coil100", datasets, tmp_path, unknown_share=0.2)
    with open(tmp_path / "unknown_items.csv", newline="") as handle:
        unknown = {}
        for row in csv.DictReader(handle):
            unknown.setdefault(row["split"], set()).add(row["item_id"])
    assert len(unknown["calib"]) == len(unknown["val"]) == 10
    left_out = unknown["calib"] | unknown["val"]
    catalog = {row.item_id for row in read_catalog_csv(tmp_path / "catalog.csv")}
    assert not catalog & left_out and len(left_out) == round(0.2 * (len(catalog) + len(left_out)))
    assert not {q.item_id for q in read_queries_csv(tmp_path / "queries_train.csv")} & left_out
    for split in ("calib", "val"):
        items = {q.item_id for q in read_queries_csv(tmp_path / f"queries_{split}.csv")}
        assert items - catalog == unknown[split]
        assert counts[f"{split}_unknown_queries"] > 0
    argv = ["--datasets", str(datasets), "--out", str(tmp_path / "seed1"), "--unknown-share", "0.2"]
    assert roboeye_main(["protocol", "coil100", *argv, "--unknown-seed", "1"]) == 0
    with open(tmp_path / "seed1" / "unknown_items.csv", newline="") as handle:
        other = {row["item_id"] for row in csv.DictReader(handle)}
    assert len(other) == len(left_out) and other != left_out
