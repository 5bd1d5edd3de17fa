"""Under load: the re-ranker killed and restarted, catalogs swapped, refused and watched."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import grpc
import pytest
from faults_helpers import Outcome, load_run, report

from indexer.gate_train import publish_with_gate
from roboeye.bundle import read_manifest, resolve_bundle
from roboeye.gate import TrainedGate
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.catalog_service import AdminConfig
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker

# -- re-ranker faults -----------------------------------------------------------------------------


def test_reranker_killed_mid_load_degrades_then_recovers(stack, coil_root, query_request):
    reranker, embed_gate = stack()
    target = f"127.0.0.1:{embed_gate.port}"
    before = load_run(target, query_request, 8, 4)
    reranker.stop(0)
    during = load_run(target, query_request, 8, 4, timeout=3.0)
    revived = create_reranker(RerankConfig(coil_root, address=f"127.0.0.1:{reranker.port}"))
    try:
        deadline = time.monotonic() + 10
        after: list[Outcome] = []
        while time.monotonic() < deadline:
            after = load_run(target, query_request, 4, 2)
            if not any(o.response.degraded for o in after):
                break
            time.sleep(0.2)
    finally:
        revived.stop(0)
    outcomes = before + during + after
    report("reranker killed: before", before)
    report("reranker killed: during", during)
    report("reranker killed: after restart", after)
    assert all(o.code == grpc.StatusCode.OK for o in outcomes), [o.code for o in outcomes]
    assert not any(o.response.degraded for o in before)
    assert all(o.response.degraded and o.response.degraded_reason == "reranker_unavailable" for o in during)
    assert all(len(o.response.matches) == 5 for o in during)  # the 2D ranking, never an empty answer
    assert max(o.seconds for o in during) < 3.0
    assert not any(o.response.degraded for o in after), "no recovery after the re-ranker came back"


# -- catalog swaps --------------------------------------------------------------------------------


def _publish_new_version(root: Path) -> str:
    bundle = read_manifest(root)
    gate = TrainedGate.load(bundle.file("gate.pt"), bundle.content.dimension)
    return publish_with_gate(bundle, gate, {"note": "swap test"}).version


def test_catalog_swap_mid_load_has_no_errors_and_one_switch(stack, coil_root, query_request):
    reranker, embed_gate = stack(embed_gate={"admin": AdminConfig()}, reranker={"admin": AdminConfig()})
    old = resolve_bundle(coil_root).name
    target = f"127.0.0.1:{embed_gate.port}"
    outcomes: list[Outcome] = []
    runner = threading.Thread(
        target=lambda: outcomes.extend(load_run(target, query_request, 40, 4, pause=0.02))
    )
    runner.start()
    time.sleep(0.5)
    swap_started = time.monotonic()
    new = _publish_new_version(coil_root)
    for server in (reranker, embed_gate):  # the re-ranker first: it keeps the old version too
        with grpc.insecure_channel(f"127.0.0.1:{server.admin_port}") as channel:
            response = pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(), timeout=30)
            assert (response.previous_version, response.catalog_version, response.changed) == (old, new, True)
    swapped = time.monotonic()
    runner.join()
    report("catalog swap", outcomes)
    assert all(o.code == grpc.StatusCode.OK for o in outcomes)
    assert not any(o.response.degraded for o in outcomes)
    assert {o.response.catalog_version for o in outcomes} == {old, new}
    assert all(o.response.catalog_version == old for o in outcomes if o.started + o.seconds < swap_started)
    assert all(o.response.catalog_version == new for o in outcomes if o.started > swapped)


def test_embed_gate_ahead_of_reranker_answers_from_2d(stack, coil_root, query_request):
    reranker, embed_gate = stack(embed_gate={"admin": AdminConfig()})
    new = _publish_new_version(coil_root)
    with grpc.insecure_channel(f"127.0.0.1:{embed_gate.admin_port}") as channel:
        assert pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(), timeout=30).catalog_version == new
    (outcome,) = load_run(f"127.0.0.1:{embed_gate.port}", query_request, 1, 1)
    assert outcome.response.degraded and outcome.response.degraded_reason == "catalog_mismatch"
    assert outcome.response.catalog_version == new


def test_a_bad_bundle_is_refused_and_the_old_one_keeps_serving(stack, coil_root, query_request):
    _, embed_gate = stack(embed_gate={"admin": AdminConfig()})
    serving = resolve_bundle(coil_root).name
    broken = coil_root / "broken-version"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    try:
        with grpc.insecure_channel(f"127.0.0.1:{embed_gate.admin_port}") as channel:
            with pytest.raises(grpc.RpcError) as error:
                pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(bundle=broken.name), timeout=30)
    finally:
        shutil.rmtree(broken)
    assert error.value.code() == grpc.StatusCode.UNAVAILABLE and "still serving" in error.value.details()
    (outcome,) = load_run(f"127.0.0.1:{embed_gate.port}", query_request, 1, 1)
    assert outcome.code == grpc.StatusCode.OK and outcome.response.catalog_version == serving


def test_watching_the_publish_pointer_swaps_by_itself(stack, coil_root, query_request):
    _, embed_gate = stack(embed_gate={"watch_seconds": 0.2})
    new = _publish_new_version(coil_root)
    deadline = time.monotonic() + 15
    version = ""
    while time.monotonic() < deadline and version != new:
        (outcome,) = load_run(f"127.0.0.1:{embed_gate.port}", query_request, 1, 1)
        version = outcome.response.catalog_version
        time.sleep(0.1)
    assert version == new
