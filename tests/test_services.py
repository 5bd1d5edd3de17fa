"""Both services over real gRPC on loopback, identifying real photos; every bad input through the wire."""

import io
import json
import subprocess
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from PIL import Image
from prometheus_client import REGISTRY

import roboeye_cli.main as cli
from indexer.csv_files import read_queries_csv
from roboeye.answers import IdentifyRequest, RerankPolicy, StageTwoScores
from roboeye.bundle import resolve_bundle
from roboeye.errors import InvalidInputError
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.embed_gate import server as embed_gate_server
from services.embed_gate.client import IdentifierClient
from services.embed_gate.server import EmbedGateConfig
from services.geometric_rerank import server as rerank_server
from services.geometric_rerank.server import RerankConfig, RerankJob
from services.testing import start_both


@pytest.fixture(scope="module")
def stack(coil_root):
    reranker = rerank_server.create_server(RerankConfig(coil_root))
    embed_gate = embed_gate_server.create_server(EmbedGateConfig(coil_root, f"127.0.0.1:{reranker.port}"))
    yield reranker, embed_gate
    embed_gate.stop(0)
    reranker.stop(0)


@pytest.fixture(scope="module")
def stub(stack):
    with grpc.insecure_channel(f"127.0.0.1:{stack[1].port}") as channel:
        yield pb_grpc.IdentifierStub(channel)


@pytest.fixture(scope="module")
def test_queries(coil_protocol):
    return read_queries_csv(coil_protocol[2])


def _views(query):
    return [p.read_bytes() for p in query.images]


def test_health_and_reflection(stack):
    for running, name in ((stack[0], "roboeye.v1.Reranker"), (stack[1], "roboeye.v1.Identifier")):
        with grpc.insecure_channel(f"127.0.0.1:{running.port}") as channel:
            status = (
                health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=name)).status
            )
            assert status == health_pb2.HealthCheckResponse.SERVING
            responses = reflection_pb2_grpc.ServerReflectionStub(channel).ServerReflectionInfo(
                iter([reflection_pb2.ServerReflectionRequest(list_services="")])
            )
            names = {s.name for s in next(responses).list_services_response.service}
            assert name in names and "grpc.health.v1.Health" in names


def test_identifies_real_photos_through_both_services(stack, test_queries):
    client = IdentifierClient(f"127.0.0.1:{stack[1].port}")
    hits = 0
    for query in test_queries[:12]:
        answer = client.identify(IdentifyRequest(views=_views(query), policy=RerankPolicy.ALWAYS))
        assert answer.reranked and not answer.degraded
        assert len(answer.matches) == 5 and answer.matches[0].geometric_score is not None
        hits += answer.matches[0].item_id == query.item_id
    assert hits >= 9
    info = client.catalog_info()
    assert (info.item_count, info.reference_count, info.gate_loaded) == (8, 32, True)
    assert info.embedder_backend == "rootsift_vlad" and info.scorer_backend == "sift_ransac"
    client.close()


def _png(size):
    buffer = io.BytesIO()
    Image.new("RGB", size).save(buffer, format="PNG")
    return buffer.getvalue()


@pytest.mark.parametrize(
    "request_fields, message",
    [
        ({"views": []}, "no views"),
        ({"views": [b"\xff\xd8\xff\xe0 not really a jpeg"]}, "view 1"),
        ({"views": [_png((4, 4))]}, "at least 16 px"),
        ({"views": [_png((64, 64))] * 4}, "got 4 views, at most 3"),
        ({"top_k": 1000}, "top_k is 1000"),
        ({"candidate_item_ids": ["obj002", "no-such-item"]}, "'no-such-item'"),
    ],
)
def test_bad_input_is_invalid_argument_over_grpc(stub, test_queries, request_fields, message):
    fields = {"views": _views(test_queries[0]), **request_fields}
    with pytest.raises(grpc.RpcError) as error:
        stub.Identify(pb.IdentifyRequest(**fields), timeout=10)
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert message in error.value.details()


def test_oversized_message_is_refused_by_the_transport(stub):
    with pytest.raises(grpc.RpcError) as error:
        stub.Identify(pb.IdentifyRequest(views=[b"\0" * (40 * 1024 * 1024)]), timeout=10)
    assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_reranker_down_gives_degraded_2d_answers(coil_root, test_queries):
    lonely = embed_gate_server.create_server(
        EmbedGateConfig(coil_root, "127.0.0.1:1")
    )  # nothing listens on port 1
    try:
        client = IdentifierClient(f"127.0.0.1:{lonely.port}")
        answer = client.identify(IdentifyRequest(views=_views(test_queries[0]), policy=RerankPolicy.ALWAYS))
        assert answer.degraded and answer.degraded_reason == "reranker_unavailable" and not answer.reranked
        assert len(answer.matches) == 5
        client.close()
    finally:
        lonely.stop(0)


def test_reranker_on_another_catalog_version_is_not_trusted(coil_root, test_queries):
    current = resolve_bundle(coil_root)
    older = next(p for p in coil_root.iterdir() if p.is_dir() and p != current and not p.name.startswith("."))
    stale = rerank_server.create_server(RerankConfig(older))
    gate = embed_gate_server.create_server(EmbedGateConfig(coil_root, f"127.0.0.1:{stale.port}"))
    try:
        client = IdentifierClient(f"127.0.0.1:{gate.port}")
        answer = client.identify(IdentifyRequest(views=_views(test_queries[0]), policy=RerankPolicy.ALWAYS))
        assert answer.degraded and answer.degraded_reason == "catalog_mismatch"
        client.close()
    finally:
        gate.stop(0)
        stale.stop(0)


def test_eval_through_the_server_matches_in_process(stack, coil_root, coil_protocol, capsys):
    queries = str(coil_protocol[2])
    results = []
    for source in (["--bundle", str(coil_root)], ["--server", f"127.0.0.1:{stack[1].port}"]):
        assert cli.main(["eval", *source, "--queries", queries, "--policy", "always", "--json"]) == 0
        results.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    local, remote = results
    for key in ("recall@1", "recall@2", "recall@3", "mrr", "fire_rate", "queries", "seconds_per_query"):
        assert key in local
    for key in ("recall@1", "recall@2", "recall@3", "mrr", "fire_rate", "queries"):
        assert local[key] == pytest.approx(remote[key])


def test_services_as_separate_processes(coil_root, test_queries, capsys):
    processes = start_both(coil_root)
    embed_gate = processes[1]
    try:
        image = str(test_queries[0].images[0])
        assert cli.main(["identify", "--server", embed_gate.target, "--policy", "always", image]) == 0
        out = capsys.readouterr().out
        assert "reranked=True" in out and test_queries[0].item_id in out
        not_an_image = Path(__file__)  # the service refuses it: one line, not a traceback
        assert cli.main(["identify", "--server", embed_gate.target, str(not_an_image)]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("roboeye: INVALID_ARGUMENT: view 1") and "\n" not in err
        client = subprocess.run(  # a client command starts without loading torch
            [sys.executable, "-c", "import sys, services.embed_gate.client; print('torch' in sys.modules)"],
            capture_output=True,
            text=True,
            check=True,
        )
        assert client.stdout.strip() == "False"
    finally:
        codes = [p.stop() for p in reversed(processes)]
    assert codes == [0] * len(processes)  # SIGTERM is a clean exit


def test_the_reranker_times_each_part_of_stage_two_and_each_read():
    def count(part: str) -> float:
        labels = {"service": "geometric_rerank", "stage": part}
        return REGISTRY.get_sample_value("roboeye_stage_seconds_count", labels) or 0.0

    class Engine:
        def rerank(self, version, images, reference_ids, stop, features, read_text):
            if not reference_ids:
                raise InvalidInputError("no reference ids to re-rank against")
            words = [] if read_text else None  # read, if nothing was seen
            return StageTwoScores(np.zeros(len(reference_ids), np.float32), words=words, read_seconds=0.3)

    before = {part: count(part) for part in ("prepare", "pairs", "read")}
    jobs = [RerankJob("v1", [None], [0], read_text=True), RerankJob("v1", [None], [0, 1])]
    jobs.append(RerankJob("v1", [None], []))  # refused: counted nowhere
    results = rerank_server._run_jobs(Engine(), jobs)
    assert isinstance(results[2], InvalidInputError) and results[0].words == []
    assert {part: count(part) - n for part, n in before.items()} == {"prepare": 2, "pairs": 2, "read": 1}
