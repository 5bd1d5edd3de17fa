"""Shared fixtures. Real photos come from ../shared/datasets; tests needing them skip when it is absent."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATASETS = SHARED / "datasets"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", help="also run the long variants marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long variant: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def require_datasets() -> Path:
    if not (DATASETS / "coil100" / "manifest.csv").is_file():
        pytest.skip(f"real photos not found: {DATASETS} is absent (the shared folder beside the repo)")
    return DATASETS


def coil_subset(out: Path, objects: int = 8) -> tuple[Path, Path, Path]:
    """A small coil100 protocol: catalog poses 0/90/180/270, train poses 45/135, test poses 30/210/300."""
    datasets = require_datasets()
    with open(datasets / "coil100" / "manifest.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    chosen = sorted({r["object_id"] for r in rows})[:objects]
    catalog, train, test = (
        [["item_id", "image"]],
        [["query_id", "item_id", "image"]],
        [["query_id", "item_id", "image"]],
    )
    for r in rows:
        if r["object_id"] not in chosen:
            continue
        pose = int(r["view_or_role"].split(":")[1])
        image = str(datasets / "coil100" / r["path"])
        if pose % 90 == 0:
            catalog.append([r["object_id"], image])
        elif pose in (45, 135):
            train.append([f"train-{r['object_id']}-{pose}", r["object_id"], image])
        elif pose in (30, 210, 300):
            test.append([f"test-{r['object_id']}-{pose}", r["object_id"], image])
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, table in (("catalog.csv", catalog), ("train.csv", train), ("test.csv", test)):
        with open(out / name, "w", newline="") as handle:
            csv.writer(handle).writerows(table)
        paths.append(out / name)
    return paths[0], paths[1], paths[2]


@pytest.fixture(scope="session")
def coil_protocol(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    return coil_subset(tmp_path_factory.mktemp("coil"))


@pytest.fixture(scope="session")
def coil_root(tmp_path_factory: pytest.TempPathFactory, coil_protocol: tuple[Path, Path, Path]) -> Path:
    """A published root over the coil subset, with a gate trained on its training queries."""
    from indexer.build import build_bundle
    from indexer.csv_files import read_queries_csv
    from indexer.evaluate import local_engine
    from indexer.gate_train import train_and_publish
    from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
    from roboeye.gate import GateTrainingConfig

    catalog, train, _ = coil_protocol
    root = tmp_path_factory.mktemp("coil_bundle")
    build_bundle(
        catalog, root, RootSiftVladEmbedder(), SiftRansacScorer(), pool_size=8, progress=lambda _: None
    )
    train_and_publish(
        root,
        read_queries_csv(train),
        local_engine(root).identify,
        GateTrainingConfig(),
        progress=lambda _: None,
    )
    return root
