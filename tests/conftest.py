"""Shared fixtures. Real photos come from ../shared/datasets; tests needing them skip when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest
from numerics import THREADS_ENV, use_threads
from shared_data import coil_subset


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", help="also run the long variants marked slow")


def pytest_configure(config: pytest.Config) -> None:
    import os

    if os.environ.get(THREADS_ENV):
        use_threads(1)  # the count comes from the environment; the default is not used


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long variant: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def coil_protocol(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    return coil_subset(tmp_path_factory.mktemp("coil"))


@pytest.fixture(scope="session")
def coil_root(tmp_path_factory: pytest.TempPathFactory, coil_protocol: tuple[Path, Path, Path]) -> Path:
    """A published root over the coil subset, with a gate trained on its training queries."""
    from indexer.build import build_bundle
    from indexer.csv_files import read_queries_csv
    from indexer.gate_train import train_and_publish
    from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
    from roboeye.gate import GateTrainingConfig

    catalog, train, _ = coil_protocol
    root = tmp_path_factory.mktemp("coil_bundle")
    build_bundle(
        catalog, root, RootSiftVladEmbedder(), SiftRansacScorer(), pool_size=8, progress=lambda _: None
    )
    # 16 queries cannot teach a gate by the product's rules; the tests need a learned one to serve
    config = GateTrainingConfig(max_teachable_recall=1.01, min_changed_queries=0)
    train_and_publish(root, read_queries_csv(train), config, progress=lambda _: None)
    return root
