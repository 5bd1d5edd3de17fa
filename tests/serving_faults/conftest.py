"""Production behaviour under faults, on real servers on loopback. Loops are bounded and stop by themselves.

Long variants (10,000 fuzz requests) run with --runslow.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from faults_helpers import ALWAYS

from indexer.csv_files import read_queries_csv
from roboeye.v1 import roboeye_pb2 as pb
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker


@pytest.fixture(scope="module")
def coil_root(coil_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private copy of the session's published root: these tests publish new versions into it, which
    the tests that read the shared root's manifest must not see."""
    copy = tmp_path_factory.mktemp("faults") / "catalog"
    shutil.copytree(coil_root, copy)
    return copy


@pytest.fixture(scope="module")
def query_request(coil_protocol) -> pb.IdentifyRequest:
    query = read_queries_csv(coil_protocol[2])[0]
    return pb.IdentifyRequest(views=[p.read_bytes() for p in query.images], rerank_policy=ALWAYS)


@pytest.fixture()
def stack(coil_root):
    """A re-ranker and an embed-gate on free ports; stopped after the test."""
    started = []

    def start(embed_gate: dict | None = None, reranker: dict | None = None):
        rr = create_reranker(RerankConfig(coil_root, **(reranker or {})))
        started.append(rr)
        eg = create_embed_gate(EmbedGateConfig(coil_root, f"127.0.0.1:{rr.port}", **(embed_gate or {})))
        started.append(eg)
        return rr, eg

    yield start
    for server in reversed(started):
        server.stop(0)
