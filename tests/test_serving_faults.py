"""Production behaviour under faults, on real servers on loopback. Loops are bounded and stop by themselves.

Long variants (10,000 fuzz requests) run with --runslow.
"""

from __future__ import annotations

import io
import random
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import urllib.request
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
from certs import certificates
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image

from indexer.csv_files import read_queries_csv
from indexer.gate_train import publish_with_gate
from roboeye.bundle import read_manifest, resolve_bundle
from roboeye.errors import InvalidInputError
from roboeye.gate import TrainedGate
from roboeye.identify import IdentifyCatalog
from roboeye.images import ImageLimits, decode_image
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import metrics
from services.common.batching import BatchingConfig
from services.common.catalog_service import AdminConfig
from services.common.tls import ChannelTls, ServerTls
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker
from services.testing import ServiceProcess

ALWAYS = pb.RERANK_POLICY_ALWAYS


@dataclass
class Outcome:
    started: float
    seconds: float
    code: grpc.StatusCode
    response: pb.IdentifyResponse | None


def identify_once(stub: pb_grpc.IdentifierStub, request: pb.IdentifyRequest, timeout: float) -> Outcome:
    start = time.monotonic()
    try:
        response = stub.Identify(request, timeout=timeout)
        return Outcome(start, time.monotonic() - start, grpc.StatusCode.OK, response)
    except grpc.RpcError as exc:
        return Outcome(start, time.monotonic() - start, exc.code(), None)


def load_run(
    target: str,
    request: pb.IdentifyRequest,
    count: int,
    concurrency: int,
    timeout: float = 5.0,
    pause: float = 0.0,
) -> list[Outcome]:
    """``count`` calls from ``concurrency`` threads, in start order."""
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.IdentifierStub(channel)

        def call(_: int) -> Outcome:
            time.sleep(pause)
            return identify_once(stub, request, timeout)

        with ThreadPoolExecutor(concurrency) as pool:
            outcomes = list(pool.map(call, range(count)))
    return sorted(outcomes, key=lambda o: o.started)


def report(name: str, outcomes: list[Outcome]) -> None:
    """One line of figures per fault run (shown with pytest -s; quoted in the closing notes)."""
    ok = [o.seconds for o in outcomes if o.code == grpc.StatusCode.OK]
    codes = sorted({o.code.name for o in outcomes})
    p50, p99 = (np.percentile(ok, 50) * 1000, np.percentile(ok, 99) * 1000) if ok else (float("nan"),) * 2
    print(
        f"\n[{name}] tried {len(outcomes)}, OK {len(ok)}, codes {codes}, p50 {p50:.0f} ms, p99 {p99:.0f} ms"
    )


def health(target: str, service: str = "") -> int:
    with grpc.insecure_channel(target) as channel:
        return (
            health_pb2_grpc.HealthStub(channel)
            .Check(health_pb2.HealthCheckRequest(service=service), timeout=2)
            .status
        )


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


# -- hostile input ----------------------------------------------------------------------------------


def _png_declaring(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    header = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))
    return header + struct.pack(">I", 1 << 20) + b"IDAT"


def _encoded(rgb: np.ndarray, fmt: str) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format=fmt)
    return buffer.getvalue()


def malformed_requests(
    count: int, seed: int, base_views: list[bytes]
) -> list[tuple[pb.IdentifyRequest, str]]:
    """Seeded hostile requests, each with the kind of damage done to it."""
    rng = random.Random(seed)
    image = np.asarray(Image.open(io.BytesIO(base_views[0])).convert("RGB"))
    valid = {fmt: _encoded(image, fmt) for fmt in ("JPEG", "PNG", "WEBP")}
    tiny = _encoded(np.zeros((1, 1, 3), np.uint8), "PNG")
    cases = []
    for i in range(count):
        kind = i % 10
        views: list[bytes] = [base_views[0]]
        fields: dict = {}
        if kind == 0:  # truncated
            data = valid[rng.choice(list(valid))]
            views = [data[: rng.randrange(1, len(data) * 3 // 4)]]
        elif kind == 1:  # corrupted magic
            data = bytearray(valid[rng.choice(list(valid))])
            data[rng.randrange(0, 4)] ^= 0xFF
            views = [bytes(data)]
        elif kind == 2:  # random bytes
            views = [rng.randbytes(rng.randrange(1, 4096))]
        elif kind == 3:  # zero-size
            views = [b""]
        elif kind == 4:  # 1x1
            views = [tiny]
        elif kind == 5:  # huge declared dimensions
            views = [_png_declaring(rng.randrange(9000, 1 << 30), rng.randrange(9000, 1 << 30))]
        elif kind == 6:  # wrong view counts
            views = [] if rng.random() < 0.5 else [base_views[0]] * rng.randrange(4, 9)
        elif kind == 7:  # unknown ids
            fields["candidate_item_ids"] = [f"unknown-{rng.randrange(1 << 30)}"]
        elif kind == 8:  # absurd top_k
            fields["top_k"] = rng.choice([101, 10_000, (1 << 32) - 1])
        else:  # one good view, one damaged
            data = valid[rng.choice(list(valid))]
            views = [base_views[0], data[: rng.randrange(1, len(data) // 2)]]
        cases.append((pb.IdentifyRequest(views=views, rerank_policy=ALWAYS, **fields), str(kind)))
    return cases


def _rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _expect_invalid(request: pb.IdentifyRequest) -> bool:
    """Our own verdict on a request, from the same checks the server applies."""
    if not 1 <= len(request.views) <= 3 or request.top_k > 100 or request.candidate_item_ids:
        return True
    try:
        for view in request.views:
            decode_image(view, ImageLimits())
    except InvalidInputError:
        return True
    return False


def _fuzz(stack, query_request, count: int) -> None:
    _, embed_gate = stack()
    target = f"127.0.0.1:{embed_gate.port}"
    cases = malformed_requests(count, seed=7, base_views=list(query_request.views))
    expected_invalid = [_expect_invalid(request) for request, _ in cases]
    assert sum(expected_invalid) >= 0.99 * count  # the generator really makes bad requests
    rss_before = _rss_bytes()
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.IdentifierStub(channel)
        with ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(lambda case: identify_once(stub, case[0], 10.0), cases))
    growth = _rss_bytes() - rss_before
    wrong = [
        (kind, o.code)
        for (_, kind), o, invalid in zip(cases, outcomes, expected_invalid, strict=True)
        if (o.code == grpc.StatusCode.INVALID_ARGUMENT) != invalid
        or o.code not in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT)
    ]
    assert not wrong, wrong[:10]
    assert health(target) == health_pb2.HealthCheckResponse.SERVING
    assert growth < 300 * 1024 * 1024, f"RSS grew by {growth / 2**20:.0f} MiB over {count} hostile requests"
    print(
        f"fuzz: {count} requests, {sum(expected_invalid)} INVALID_ARGUMENT, "
        f"RSS growth {growth / 2**20:.1f} MiB"
    )


def test_fuzz_1000_malformed_requests(stack, query_request):
    _fuzz(stack, query_request, 1000)


@pytest.mark.slow
def test_fuzz_10000_malformed_requests(stack, query_request):
    _fuzz(stack, query_request, 10_000)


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
    gate = TrainedGate.load(bundle.file("gate.pt"), bundle.data["dimension"])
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
    assert np.median([o.seconds for o in refused]) < 0.05
    baseline = np.median([o.seconds for o in alone])
    assert np.median([o.seconds for o in admitted]) < 6 * baseline + 0.1  # generous: a shared 2-core CI box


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
