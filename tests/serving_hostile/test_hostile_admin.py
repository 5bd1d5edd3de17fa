"""Hostile callers of the admin port: forged reloads, pointer files, logging, mutual-TLS identities."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import grpc
import pytest
from certs import certificates
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hostile_helpers import ALWAYS, identify, measured, reload, reload_counts, status_of, still_healthy

from roboeye.bundle import MANIFEST, POINTER, resolve_bundle
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.catalog_service import AdminConfig
from services.common.tls import ChannelTls, ServerTls
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker

# -- 1. Admin -------------------------------------------------------------------------------------


def test_admin_is_not_served_on_the_identify_port(stack, query_views):
    for port in (stack.embed_gate.port, stack.reranker.port):
        code, _ = status_of(lambda port=port: reload(port))
        assert code == grpc.StatusCode.UNIMPLEMENTED
    assert reload(stack.embed_gate.admin_port).changed is False
    still_healthy(stack, query_views)


def test_admin_off_loopback_needs_mutual_tls_and_an_allow_list(tmp_path):
    with pytest.raises(ValueError, match="not loopback"):
        AdminConfig("0.0.0.0:0")
    certs = certificates(tmp_path)
    with pytest.raises(ValueError, match="not loopback"):
        AdminConfig("0.0.0.0:0", ServerTls(certs["server.pem"], certs["server.key"], certs["ca.pem"]))
    AdminConfig(
        "0.0.0.0:0", ServerTls(certs["server.pem"], certs["server.key"], certs["ca.pem"]), ("reindex",)
    )


def _forge(root: Path, name: str, version: str) -> Path:
    """A copy of the published directory with forged item ids and ``version`` in its manifest."""
    genuine = resolve_bundle(root)
    forged = root / name
    shutil.copytree(genuine, forged)
    table = json.loads((forged / "references.json").read_text())
    table["item_ids"] = [f"forged-{i}" for i in table["item_ids"]]
    (forged / "references.json").write_text(json.dumps(table))
    data = json.loads((forged / MANIFEST).read_text())
    data["version"] = version
    from roboeye.bundle import sha256_file

    data["files"]["references.json"]["sha256"] = sha256_file(forged / "references.json")
    (forged / MANIFEST).write_text(json.dumps(data))
    return forged


def test_reload_takes_only_a_version_name_and_refuses_forged_directories(stack, root, tmp_path, query_views):
    published = resolve_bundle(root).name
    elsewhere = _forge(root, "elsewhere-build", published)
    shutil.move(elsewhere, tmp_path / published)  # built outside the publish root, named as the published one
    outside = tmp_path / published
    posing = _forge(root, "posing-as-published", published)  # inside the root, manifest names the published
    try:
        with measured("1: forged Reload attempts") as cost:
            for bundle in (str(outside), str(tmp_path), "../" + published, "/etc"):
                code, details = status_of(lambda b=bundle: reload(stack.embed_gate.admin_port, b))
                assert code == grpc.StatusCode.INVALID_ARGUMENT and "version name" in details, (
                    bundle,
                    details,
                )
            code, details = status_of(lambda: reload(stack.embed_gate.admin_port, posing.name))
            assert code == grpc.StatusCode.UNAVAILABLE and "named after its manifest version" in details
        with grpc.insecure_channel(stack.target) as channel:
            info = pb_grpc.IdentifierStub(channel).CatalogInfo(pb.CatalogInfoRequest(), timeout=5)
        assert info.catalog_version == published
        answer = identify(stack, pb.IdentifyRequest(views=query_views[:1], rerank_policy=ALWAYS))
        assert not any(m.item_id.startswith("forged-") for m in answer.matches)
        assert reload(stack.embed_gate.admin_port).changed is False
        assert cost.seconds < 5
    finally:
        shutil.rmtree(posing)
    still_healthy(stack, query_views)


def test_reload_errors_never_echo_a_pointer_file(stack, tmp_path):
    secret = tmp_path / "secret"
    secret.mkdir()
    (secret / POINTER).write_text("db-password=hunter2\n")
    for bundle in (str(secret), "db-password=hunter2"):
        code, details = status_of(lambda b=bundle: reload(stack.embed_gate.admin_port, b))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "hunter2" not in details


def test_every_reload_is_logged_at_warning_with_the_caller_and_counted(stack, caplog):
    before = reload_counts("embed_gate")
    with caplog.at_level(logging.WARNING, logger="services.common.bundle_holder"):
        reload(stack.embed_gate.admin_port)
        status_of(lambda: reload(stack.embed_gate.admin_port, "no-such-version"))
    after = reload_counts("embed_gate")
    assert after["unchanged"] == before["unchanged"] + 1 and after["refused"] == before["refused"] + 1
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert sum("reload by ipv4:127.0.0.1:" in line for line in lines) >= 2, lines


# -- 6. authorisation with mTLS -------------------------------------------------------------------


def test_mutual_tls_admits_only_allowed_identities_per_method(root, tmp_path, query_views):
    certs = certificates(tmp_path, ("server", "embed-gate", "reindex", "intruder"))
    server_tls = ServerTls(certs["server.pem"], certs["server.key"], client_ca=certs["ca.pem"])
    reranker = create_reranker(
        RerankConfig(
            root,
            tls=server_tls,
            allow_clients=("embed-gate",),
            admin=AdminConfig("127.0.0.1:0", server_tls, ("reindex",)),
        )
    )
    try:

        def channel(port: int, who: str) -> grpc.Channel:
            tls = ChannelTls(
                certs["ca.pem"], certs[f"{who}.pem"], certs[f"{who}.key"], server_name="localhost"
            )
            return grpc.secure_channel(
                f"127.0.0.1:{port}",
                tls.credentials(),
                options=[("grpc.ssl_target_name_override", "localhost")],
            )

        version = resolve_bundle(root).name
        request = pb.RerankRequest(catalog_version=version, views=query_views[:1], reference_ids=[0])
        results = {}
        for who in ("embed-gate", "reindex", "intruder"):
            with channel(reranker.port, who) as c:
                results["rerank", who] = status_of(
                    lambda c=c: pb_grpc.RerankerStub(c).Rerank(request, timeout=10)
                )[0]
                health = health_pb2_grpc.HealthStub(c).Check(health_pb2.HealthCheckRequest(), timeout=5)
                assert (
                    health.status == health_pb2.HealthCheckResponse.SERVING
                )  # probes need no allow-list entry
            with channel(reranker.admin_port, who) as c:
                results["admin", who] = status_of(
                    lambda c=c: pb_grpc.AdminStub(c).Reload(pb.ReloadRequest(), timeout=10)
                )[0]
        ok, denied = grpc.StatusCode.OK, grpc.StatusCode.PERMISSION_DENIED
        assert results == {
            ("rerank", "embed-gate"): ok,
            ("rerank", "reindex"): denied,
            ("rerank", "intruder"): denied,
            ("admin", "embed-gate"): denied,
            ("admin", "reindex"): ok,
            ("admin", "intruder"): denied,
        }
    finally:
        reranker.stop(0)
