"""Processes under faults: the indexer killed mid-build, SIGTERM under load, overload."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
from faults_helpers import Outcome, health, load_run, report
from grpc_health.v1 import health_pb2

from roboeye.bundle import read_manifest, resolve_bundle
from roboeye.identify import IdentifyCatalog
from roboeye.v1 import roboeye_pb2 as pb
from services.common.batching import BatchingConfig
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker
from services.testing import ServiceProcess

# -- indexer crashes ------------------------------------------------------------------------------


def test_indexer_killed_at_random_points_never_publishes_a_partial_bundle(tmp_path, coil_protocol):
    catalog = tmp_path / "catalog.csv"
    lines = coil_protocol[0].read_text().splitlines()
    catalog.write_text("\n".join(lines[:9]) + "\n")  # 2 items, 8 references
    root = tmp_path / "root"
    command = [
        sys.executable,
        "-m",
        "roboeye_cli",
        "index",
        "build",
        "--catalog",
        str(catalog),
        "--out",
        str(root),
    ]
    subprocess.run(command, check=True, capture_output=True, timeout=300)
    first = resolve_bundle(root).name
    rng = random.Random(3)
    published = {first}
    for _ in range(3):
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.5, 8.0))
        process.send_signal(signal.SIGKILL)
        process.wait()
        current = read_manifest(root)  # verifies every checksum of the published bundle
        published.add(current.version)
        assert IdentifyCatalog.load(root).version == current.version
    assert resolve_bundle(root).name in published
    for version in published:
        read_manifest(root / version)  # every published version is complete
    visible = {p.name for p in root.iterdir() if not p.name.startswith(".")}
    assert visible <= published | {"CURRENT"}  # killed builds leave only hidden staging folders


# -- shutdown and overload ------------------------------------------------------------------------


def test_sigterm_under_load_drops_no_call_in_flight(coil_root, query_request):
    reranker = create_reranker(RerankConfig(coil_root))
    try:
        service = ServiceProcess(
            "embed-gate",
            ["embed-gate", "--bundle", str(coil_root), "--reranker", f"127.0.0.1:{reranker.port}",
             "--drain-seconds", "1.0", "--grace-seconds", "10"],
        )  # fmt: skip
        service.wait_serving()
        outcomes: list[Outcome] = []
        runner = threading.Thread(
            target=lambda: outcomes.extend(load_run(service.target, query_request, 60, 4, pause=0.05))
        )
        runner.start()
        time.sleep(1.0)
        sigterm_at = time.monotonic()
        service.process.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        status_during_drain = health(service.target)
        runner.join()
        code = service.process.wait(timeout=30)
    finally:
        reranker.stop(0)
    report("SIGTERM under load", outcomes)
    assert code == 0
    assert status_during_drain == health_pb2.HealthCheckResponse.NOT_SERVING
    started_before = [o for o in outcomes if o.started < sigterm_at + 0.9]
    assert started_before and all(o.code == grpc.StatusCode.OK for o in started_before)
    assert all(o.code in (grpc.StatusCode.OK, grpc.StatusCode.UNAVAILABLE) for o in outcomes)


def test_overload_is_refused_fast_while_admitted_calls_keep_their_latency(stack, query_request):
    _, embed_gate = stack(
        embed_gate={"batching": BatchingConfig(max_batch=1, max_queue=1), "max_concurrent_rpcs": 64}
    )
    target = f"127.0.0.1:{embed_gate.port}"
    request = pb.IdentifyRequest(views=query_request.views, rerank_policy=pb.RERANK_POLICY_NEVER)
    alone = load_run(target, request, 6, 1)
    flood = load_run(target, request, 48, 16)
    report("overload: alone", alone)
    report("overload: flood", flood)
    refused = [o for o in flood if o.code == grpc.StatusCode.RESOURCE_EXHAUSTED]
    admitted = [o for o in flood if o.code == grpc.StatusCode.OK]
    assert refused and admitted and len(refused) + len(admitted) == len(flood)
    # refused without waiting for the queue: well under what admitted calls take (the client threads
    # share the in-process server's GIL, so the absolute time swings with the 2-core box's load)
    assert np.median([o.seconds for o in refused]) < min(0.25, 0.5 * np.median([o.seconds for o in admitted]))
    baseline = np.median([o.seconds for o in alone])
    assert np.median([o.seconds for o in admitted]) < 6 * baseline + 0.1  # generous: a shared 2-core CI box
