"""The metrics endpoint under load, and mutual TLS between embed-gate and re-ranker."""

from __future__ import annotations

import urllib.request

import grpc
from certs import certificates
from faults_helpers import load_run

from roboeye.bundle import resolve_bundle
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import metrics
from services.common.tls import ChannelTls, ServerTls
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker

# -- metrics and TLS ------------------------------------------------------------------------------


def test_metrics_endpoint_exposes_stages_codes_and_catalog(stack, coil_root, query_request):
    _, embed_gate = stack()
    target = f"127.0.0.1:{embed_gate.port}"
    load_run(target, query_request, 2, 1)
    load_run(target, pb.IdentifyRequest(views=[]), 1, 1)
    port = metrics.serve_metrics(0)
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    version = resolve_bundle(coil_root).name
    for needle in (
        'roboeye_stage_seconds_bucket{le="0.1",service="embed_gate",stage="embed"}',
        'roboeye_stage_seconds_bucket{le="0.1",service="geometric_rerank",stage="pairs"}',
        'grpc_server_handled_total{grpc_code="OK",grpc_method="Identify",grpc_service="roboeye.v1.Identifier"}',
        'grpc_server_handled_total{grpc_code="INVALID_ARGUMENT",grpc_method="Identify"',
        "grpc_server_handling_seconds_bucket",
        'roboeye_catalog_info{embedder="rootsift_vlad",scorer="sift_ransac",service="embed_gate",'
        f'version="{version}"}} 1.0',
        'roboeye_gate_decisions_total{decision="rerank",policy="always"}',
        'roboeye_batch_size_bucket{batcher="embed"',
        'roboeye_queue_depth{batcher="embed",service="embed_gate"}',
    ):
        assert needle in text, needle


def test_mutual_tls_between_embed_gate_and_reranker(coil_root, query_request, tmp_path):
    certs = certificates(tmp_path)
    server_tls = ServerTls(certs["server.pem"], certs["server.key"], client_ca=certs["ca.pem"])
    reranker = create_reranker(RerankConfig(coil_root, tls=server_tls))
    trusted = ChannelTls(certs["ca.pem"], certs["client.pem"], certs["client.key"], server_name="localhost")
    anonymous = ChannelTls(certs["ca.pem"], server_name="localhost")
    servers = [reranker]
    try:
        for tls, degraded in ((trusted, False), (anonymous, True)):
            embed_gate = create_embed_gate(
                EmbedGateConfig(coil_root, f"127.0.0.1:{reranker.port}", reranker_tls=tls,
                                tls=ServerTls(certs["server.pem"], certs["server.key"]))
            )  # fmt: skip
            servers.append(embed_gate)
            credentials = ChannelTls(certs["ca.pem"], server_name="localhost").credentials()
            with grpc.secure_channel(
                f"127.0.0.1:{embed_gate.port}",
                credentials,
                options=[("grpc.ssl_target_name_override", "localhost")],
            ) as channel:
                response = pb_grpc.IdentifierStub(channel).Identify(query_request, timeout=10)
            assert response.degraded == degraded
            if degraded:
                assert response.degraded_reason == "reranker_unavailable"
    finally:
        for server in reversed(servers):
            server.stop(0)
