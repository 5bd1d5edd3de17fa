"""Hostile inputs against the serving plane (issue 14): each ends in a clear status within a bounded time
and memory, and the services stay healthy after.

Real servers on loopback over the coil subset bundle. Each test prints its worst case as
``[hostile] NAME: X s, +Y MiB`` (run with -s to see them).
"""

from __future__ import annotations

import importlib.util
import io
import json
import logging
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np
import pytest
from certs import certificates
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image
from prometheus_client import REGISTRY

from indexer.csv_files import read_queries_csv
from indexer.gate_train import publish_with_gate
from roboeye.backends import SiftRansacScorer
from roboeye.bundle import MANIFEST, POINTER, publish, read_manifest, resolve_bundle, write_atomic
from roboeye.errors import BundleError
from roboeye.gate import TrainedGate
from roboeye.identify import IdentifyCatalog
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.catalog_holder import CatalogHolder
from services.common.catalog_service import AdminConfig
from services.common.tls import ChannelTls, ServerTls
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker

ALWAYS = pb.RERANK_POLICY_ALWAYS
MiB = 1 << 20


# -- measuring ------------------------------------------------------------------------------------


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


@dataclass
class Cost:
    seconds: float = 0.0
    peak_growth: int = 0  # bytes of resident memory above the start, at the highest sample


@contextmanager
def measured(name: str) -> Iterator[Cost]:
    """Wall time and peak RSS growth (sampled every 5 ms) of the block; servers run in this process."""
    cost, start_rss, stop = Cost(), _rss(), threading.Event()

    def sample() -> None:
        while not stop.wait(0.005):
            cost.peak_growth = max(cost.peak_growth, _rss() - start_rss)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.monotonic()
    try:
        yield cost
    finally:
        cost.seconds = time.monotonic() - start
        stop.set()
        sampler.join()
        cost.peak_growth = max(cost.peak_growth, _rss() - start_rss)
        print(f"\n[hostile] {name}: {cost.seconds:.2f} s, +{cost.peak_growth / MiB:.0f} MiB")


def _code(call) -> tuple[grpc.StatusCode, str]:
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code(), exc.details() or ""
    return grpc.StatusCode.OK, ""


def _serving(port: int) -> bool:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=2).status
    return status == health_pb2.HealthCheckResponse.SERVING


def _grey_png(width: int, height: int) -> bytes:
    """A flat greyscale PNG: tiny on the wire, ``width * height`` pixels once decoded."""
    buffer = io.BytesIO()
    Image.new("L", (width, height), 128).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def _noise_jpeg(width: int, height: int, seed: int = 0) -> bytes:
    rgb = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=60)
    return buffer.getvalue()


def _reload_counts(service: str) -> dict[str, float]:
    def value(result: str) -> float:
        labels = {"service": service, "result": result}
        return REGISTRY.get_sample_value("roboeye_catalog_reloads_total", labels) or 0.0

    return {result: value(result) for result in ("swapped", "refused", "unchanged")}


# -- fixtures -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def query_views(coil_protocol) -> list[bytes]:
    return [p.read_bytes() for p in read_queries_csv(coil_protocol[2])[0].images]


@pytest.fixture(scope="module")
def root(coil_root, tmp_path_factory) -> Path:
    """A private copy of the published root: these tests write into it."""
    copy = tmp_path_factory.mktemp("hostile") / "catalog"
    shutil.copytree(coil_root, copy)
    return copy


@dataclass
class Stack:
    reranker: object
    embed_gate: object
    started: list = field(default_factory=list)

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.embed_gate.port}"


@pytest.fixture(scope="module")
def stack(root) -> Iterator[Stack]:
    reranker = create_reranker(RerankConfig(root, admin=AdminConfig()))
    embed_gate = create_embed_gate(EmbedGateConfig(root, f"127.0.0.1:{reranker.port}", admin=AdminConfig()))
    yield Stack(reranker, embed_gate)
    embed_gate.stop(0)
    reranker.stop(0)


def _identify(stack: Stack, request: pb.IdentifyRequest, timeout: float = 10) -> pb.IdentifyResponse:
    with grpc.insecure_channel(stack.target) as channel:
        return pb_grpc.IdentifierStub(channel).Identify(request, timeout=timeout)


def _reload(port: int, bundle: str = "", timeout: float = 30) -> pb.ReloadResponse:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        return pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(bundle=bundle), timeout=timeout)


def _rerank(port: int, request: pb.RerankRequest, timeout: float = 10) -> pb.RerankResponse:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        return pb_grpc.RerankerStub(channel).Rerank(request, timeout=timeout)


def _still_healthy(stack: Stack, query_views: list[bytes]) -> None:
    assert _serving(stack.embed_gate.port) and _serving(stack.reranker.port)
    answer = _identify(stack, pb.IdentifyRequest(views=query_views[:1], rerank_policy=ALWAYS))
    assert answer.matches and not answer.degraded, answer.degraded_reason


# -- 1. Admin -------------------------------------------------------------------------------------


def test_admin_is_not_served_on_the_identify_port(stack, query_views):
    for port in (stack.embed_gate.port, stack.reranker.port):
        code, _ = _code(lambda port=port: _reload(port))
        assert code == grpc.StatusCode.UNIMPLEMENTED
    assert _reload(stack.embed_gate.admin_port).changed is False
    _still_healthy(stack, query_views)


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
                code, details = _code(lambda b=bundle: _reload(stack.embed_gate.admin_port, b))
                assert code == grpc.StatusCode.INVALID_ARGUMENT and "version name" in details, (
                    bundle,
                    details,
                )
            code, details = _code(lambda: _reload(stack.embed_gate.admin_port, posing.name))
            assert code == grpc.StatusCode.UNAVAILABLE and "named after its manifest version" in details
        with grpc.insecure_channel(stack.target) as channel:
            info = pb_grpc.IdentifierStub(channel).CatalogInfo(pb.CatalogInfoRequest(), timeout=5)
        assert info.catalog_version == published
        answer = _identify(stack, pb.IdentifyRequest(views=query_views[:1], rerank_policy=ALWAYS))
        assert not any(m.item_id.startswith("forged-") for m in answer.matches)
        assert _reload(stack.embed_gate.admin_port).changed is False
        assert cost.seconds < 5
    finally:
        shutil.rmtree(posing)
    _still_healthy(stack, query_views)


def test_reload_errors_never_echo_a_pointer_file(stack, tmp_path):
    secret = tmp_path / "secret"
    secret.mkdir()
    (secret / POINTER).write_text("db-password=hunter2\n")
    for bundle in (str(secret), "db-password=hunter2"):
        code, details = _code(lambda b=bundle: _reload(stack.embed_gate.admin_port, b))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "hunter2" not in details


def test_every_reload_is_logged_at_warning_with_the_caller_and_counted(stack, caplog):
    before = _reload_counts("embed_gate")
    with caplog.at_level(logging.WARNING, logger="services.common.catalog_holder"):
        _reload(stack.embed_gate.admin_port)
        _code(lambda: _reload(stack.embed_gate.admin_port, "no-such-version"))
    after = _reload_counts("embed_gate")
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
                results["rerank", who] = _code(
                    lambda c=c: pb_grpc.RerankerStub(c).Rerank(request, timeout=10)
                )[0]
                health = health_pb2_grpc.HealthStub(c).Check(health_pb2.HealthCheckRequest(), timeout=5)
                assert (
                    health.status == health_pb2.HealthCheckResponse.SERVING
                )  # probes need no allow-list entry
            with channel(reranker.admin_port, who) as c:
                results["admin", who] = _code(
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


# -- 2. re-ranker: bounded work before validation -------------------------------------------------


def test_reranker_refuses_too_many_views_before_decoding(stack, root, query_views):
    version = resolve_bundle(root).name
    big = _grey_png(4096, 3072)  # the largest allowed view, tiny on the wire
    with measured("2: 8 max-size views to the re-ranker") as cost:
        request = pb.RerankRequest(catalog_version=version, views=[big] * 8, reference_ids=[0])
        code, details = _code(lambda: _rerank(stack.reranker.port, request))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 3 allowed" in details
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    _still_healthy(stack, query_views)


def test_reranker_checks_the_catalog_version_before_decoding(stack, query_views):
    big = _grey_png(4096, 3072)
    with measured("2: wrong catalog version, 3 max-size views") as cost:
        wrong = pb.RerankRequest(catalog_version="another-version", views=[big] * 3, reference_ids=[0])
        code, _ = _code(lambda: _rerank(stack.reranker.port, wrong))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    empty = pb.RerankRequest(catalog_version="", views=query_views[:1], reference_ids=[0])
    code, details = _code(lambda: _rerank(stack.reranker.port, empty))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "catalog_version is empty" in details


@pytest.fixture()
def slow_pairs(monkeypatch) -> float:
    """Every (view, reference) pair takes 30 ms more: the coil subset is too small to be slow by itself."""
    seconds = 0.03
    score = SiftRansacScorer.score

    def slow(self, query, references):
        time.sleep(seconds * len(references))
        return score(self, query, references)

    monkeypatch.setattr(SiftRansacScorer, "score", slow)
    return seconds


def _heavy_and_light(root: Path, query_views: list[bytes]) -> tuple[pb.RerankRequest, pb.RerankRequest]:
    version = resolve_bundle(root).name
    ids = list(range(min(64, read_manifest(root).data["reference_count"])))
    heavy = pb.RerankRequest(catalog_version=version, views=query_views[:1] * 3, reference_ids=ids)
    light = pb.RerankRequest(catalog_version=version, views=query_views[:1], reference_ids=[0])
    return heavy, light


def test_reranker_stops_a_call_whose_deadline_passed(stack, root, query_views, slow_pairs):
    heavy, light = _heavy_and_light(root, query_views)  # 3 x 32 pairs: about 3 s of work
    with measured("2: 3 views x 32 slow pairs, 0.3 s deadline, then a light call"):
        code, _ = _code(lambda: _rerank(stack.reranker.port, heavy, timeout=0.3))
        start = time.monotonic()
        _rerank(stack.reranker.port, light, timeout=10)  # queued behind the heavy one if it kept running
        behind = time.monotonic() - start
    print(f"[hostile] 2: the light call waited {behind:.2f} s")
    assert code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert behind < 0.5, f"the light call waited {behind:.2f} s behind an abandoned one"
    _still_healthy(stack, query_views)


def test_a_cancelled_rerank_frees_its_worker(stack, root, query_views, slow_pairs):
    heavy, light = _heavy_and_light(root, query_views)
    with grpc.insecure_channel(f"127.0.0.1:{stack.reranker.port}") as channel:
        stub = pb_grpc.RerankerStub(channel)
        future = stub.Rerank.future(heavy, timeout=30)
        time.sleep(0.3)
        future.cancel()
        start = time.monotonic()
        stub.Rerank(light, timeout=10)
        behind = time.monotonic() - start
    print(f"\n[hostile] 2: light call after a cancelled heavy one waited {behind:.2f} s")
    assert behind < 0.5


# -- 3. embed-gate decoding -----------------------------------------------------------------------


def test_views_beyond_the_pixel_limit_are_refused_from_the_header(stack, query_views):
    bomb = _grey_png(6000, 4000)  # 24 Mpx, ~46 KB
    with measured("3: three 24-Mpx greyscale PNGs") as cost:
        code, details = _code(
            lambda: _identify(stack, pb.IdentifyRequest(views=[bomb] * 3, rerank_policy=ALWAYS))
        )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 4096 px" in details
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    _still_healthy(stack, query_views)


def test_three_largest_allowed_views_stay_within_time_and_memory(stack, query_views):
    big = _grey_png(4096, 3072)
    with measured("3: three 4096x3072 greyscale PNGs, 2 s default deadline") as cost:
        code, _ = _code(
            lambda: _identify(stack, pb.IdentifyRequest(views=[big] * 3, rerank_policy=ALWAYS), 30)
        )
    assert code in (grpc.StatusCode.OK, grpc.StatusCode.DEADLINE_EXCEEDED)
    assert cost.seconds < 3.5, "the default 2 s deadline was not kept between views"
    assert cost.peak_growth < 700 * MiB
    _still_healthy(stack, query_views)


# -- 7. candidate lists ---------------------------------------------------------------------------


def test_a_huge_candidate_list_is_refused_before_decode(stack, query_views):
    ids = [f"unknown-item-{i:024d}" for i in range(800_000)]  # ~29 MB
    slow_view = _grey_png(4096, 3072)
    request = pb.IdentifyRequest(views=[slow_view] * 3, candidate_item_ids=ids, rerank_policy=ALWAYS)
    with measured("7: 29 MB of unknown candidate ids") as cost:
        code, details = _code(lambda: _identify(stack, request, 30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 10000 allowed" in details
    unknown = pb.IdentifyRequest(views=[slow_view] * 3, candidate_item_ids=["nope"], rerank_policy=ALWAYS)
    start = time.monotonic()
    code, details = _code(lambda: _identify(stack, unknown, 30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "not in the catalog" in details
    assert time.monotonic() - start < 0.5  # no decode ran
    assert cost.seconds < 5
    _still_healthy(stack, query_views)


def test_domain_refusals_are_logged_at_warning(stack, caplog):
    with caplog.at_level(logging.WARNING, logger="services.common.status"):
        _code(lambda: _identify(stack, pb.IdentifyRequest(views=[])))
    assert any("INVALID_ARGUMENT" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)


# -- 4. the catalog watcher -----------------------------------------------------------------------


def _wait_for(condition, seconds: float = 10.0) -> bool:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        if condition():
            return True
        time.sleep(0.05)
    return False


def _new_version(root: Path) -> str:
    bundle = read_manifest(root)
    gate = TrainedGate.load(bundle.file("gate.pt"), bundle.data["dimension"])
    return publish_with_gate(bundle, gate, {"note": "hostile"}).version


def test_the_watcher_survives_garbage_and_missing_versions_then_follows(root, tmp_path, caplog):
    root = shutil.copytree(root, tmp_path / "catalog")
    embed_gate = create_embed_gate(
        EmbedGateConfig(root, "127.0.0.1:1", watch_seconds=0.05, default_deadline_seconds=5)
    )
    try:
        published = resolve_bundle(root).name
        pointer = (root / POINTER).read_bytes()
        before = _reload_counts("embed_gate")
        with caplog.at_level(logging.WARNING, logger="services.common.catalog_holder"):
            write_atomic(root / POINTER, b"\xff\xfe")
            assert _wait_for(lambda: _reload_counts("embed_gate")["refused"] >= before["refused"] + 1)
            write_atomic(root / POINTER, b"missing-version\n")
            assert _wait_for(lambda: _reload_counts("embed_gate")["refused"] >= before["refused"] + 2)
            time.sleep(0.3)  # several polls on the same broken pointer: counted once, not every poll
            assert _reload_counts("embed_gate")["refused"] == before["refused"] + 2
        assert sum("refused" in r.getMessage() for r in caplog.records) >= 2
        assert _serving(embed_gate.port)
        write_atomic(root / POINTER, pointer)
        new = _new_version(root)
        with grpc.insecure_channel(f"127.0.0.1:{embed_gate.port}") as channel:
            stub = pb_grpc.IdentifierStub(channel)
            assert _wait_for(
                lambda: stub.CatalogInfo(pb.CatalogInfoRequest(), timeout=5).catalog_version == new
            ), f"still serving {published}: the watcher died"
    finally:
        embed_gate.stop(0)


@dataclass
class _Served:
    manifest: object
    closed: bool = False

    def close(self) -> None:
        self.closed = True


def _tiny_root(tmp_path: Path, versions: list[str]) -> Path:
    from roboeye.bundle import staged_version, write_manifest

    content = {"embedder": {"backend": "e", "config": {}}, "scorer": {"backend": "s", "config": {}},
               "dimension": 4, "reference_count": 1}  # fmt: skip
    for version in versions:
        with staged_version(tmp_path, version) as (staging, name):
            (staging / "index.faiss").write_bytes(version.encode())
            write_manifest(staging, name, content)
    publish(tmp_path, versions[0])
    return tmp_path


def test_a_misnamed_version_is_refused_once_not_reloaded_every_poll(tmp_path):
    root = _tiny_root(tmp_path, ["v1", "v2"])
    loads: list[_Served] = []

    def load(path: Path) -> _Served:
        loads.append(_Served(read_manifest(path)))
        return loads[-1]

    holder = CatalogHolder("hostile", root, load)
    (root / "v2").rename(root / "v3")  # its manifest still says v2
    write_atomic(root / POINTER, b"v3\n")
    for _ in range(20):
        holder.poll()
    assert len(loads) == 1 and holder.version == "v1"


def test_a_replaced_catalog_of_the_same_version_is_closed(tmp_path):
    root = _tiny_root(tmp_path, ["v1"])
    loads: list[_Served] = []
    holder = CatalogHolder("hostile", root, lambda p: loads.append(_Served(read_manifest(p))) or loads[-1])
    holder._install(_Served(read_manifest(root)))  # what a same-name reload used to leave behind
    assert loads[0].closed
    holder.close()


# -- 5. only checksummed files are loaded ---------------------------------------------------------


def test_a_codebook_removed_from_the_manifest_is_not_loaded(root, tmp_path):
    copy = tmp_path / "catalog"
    shutil.copytree(root, copy)
    bundle = resolve_bundle(copy)
    codebook = bundle / "vlad_codebook.npy"
    np.save(codebook, np.load(codebook)[::-1])  # reversed: changes answers
    data = json.loads((bundle / MANIFEST).read_text())
    del data["files"]["vlad_codebook.npy"]
    (bundle / MANIFEST).write_text(json.dumps(data))
    publish(copy, bundle.name)  # even re-pinned by someone who can write CURRENT
    with pytest.raises(BundleError, match="does not list: 'vlad_codebook.npy'"):
        IdentifyCatalog.load(copy)


def test_a_directory_rewritten_after_publishing_does_not_pass_the_pin(root, tmp_path):
    copy = tmp_path / "catalog"
    shutil.copytree(root, copy)
    bundle = resolve_bundle(copy)
    data = json.loads((bundle / MANIFEST).read_text())
    data["note"] = "rewritten"
    (bundle / MANIFEST).write_text(json.dumps(data))
    with pytest.raises(BundleError, match="does not match the hash"):
        IdentifyCatalog.load(copy)


# -- 7. the promote step --------------------------------------------------------------------------


def _publish_script():
    path = Path(__file__).resolve().parents[1] / "deploy" / "k8s" / "base" / "reindex" / "publish.py"
    spec = importlib.util.spec_from_file_location("reindex_publish", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_promote_refuses_a_bundle_whose_gate_is_null(tmp_path):
    from roboeye.bundle import staged_version, write_manifest

    staging = tmp_path / ".staging"
    content = {"embedder": {}, "scorer": {}, "dimension": 4, "reference_count": 1, "gate": None}
    with staged_version(staging, "v1") as (directory, name):
        (directory / "index.faiss").write_bytes(b"x")
        write_manifest(directory, name, content)
    publish(staging, "v1")
    with pytest.raises(SystemExit, match="has no gate"):
        _publish_script().promote(staging, tmp_path / "catalog", keep=2)
    assert not (tmp_path / "catalog" / POINTER).exists()
