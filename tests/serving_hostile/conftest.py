"""Hostile inputs against the serving plane: each ends in a clear status within a bounded time and
memory, and the services stay healthy after.

Real servers on loopback over the coil subset bundle, one stack per test module. Each test prints its
worst case as ``[hostile] NAME: X s, +Y MiB`` (run with -s to see them).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from hostile_helpers import Stack

from indexer.csv_files import read_queries_csv
from services.common.catalog_service import AdminConfig
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker


@pytest.fixture(scope="module")
def query_views(coil_protocol) -> list[bytes]:
    return [p.read_bytes() for p in read_queries_csv(coil_protocol[2])[0].images]


@pytest.fixture(scope="module")
def root(coil_root, tmp_path_factory) -> Path:
    """A private copy of the published root: these tests write into it."""
    copy = tmp_path_factory.mktemp("hostile") / "catalog"
    shutil.copytree(coil_root, copy)
    return copy


@pytest.fixture(scope="module")
def stack(root) -> Iterator[Stack]:
    reranker = create_reranker(RerankConfig(root, admin=AdminConfig()))
    embed_gate = create_embed_gate(EmbedGateConfig(root, f"127.0.0.1:{reranker.port}", admin=AdminConfig()))
    yield Stack(reranker, embed_gate)
    embed_gate.stop(0)
    reranker.stop(0)
