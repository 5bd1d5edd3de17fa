"""Feedback through the embed-gate's Admin listener, on the coil photos: status codes for bad input and a
store that is down (Identify unaffected), the precision counters, the CLI, and the whole loop: an item
the catalog lacks is recorded as a new item, exported, added with ``index add``, reloaded, and then
ranked first on another photo of it."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import grpc
import pytest
from feedback_helpers import row_counts
from prometheus_client import REGISTRY
from shared_data import require_datasets

import roboeye_cli.main as cli
from indexer.csv_files import read_queries_csv
from roboeye.answers import IdentifyRequest, RerankPolicy
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.catalog_service import AdminConfig
from services.embed_gate import server as embed_gate_server
from services.embed_gate.client import IdentifierClient
from services.embed_gate.server import EmbedGateConfig
from services.geometric_rerank import server as rerank_server
from services.geometric_rerank.server import RerankConfig

NEW_ITEM = "obj-new-009"  # the id the station gives coil's ninth object, which the catalog lacks


def _new_object_photos() -> dict[int, Path]:
    """Pose (degrees) -> photo of the first coil object the 8-object test catalog leaves out."""
    datasets = require_datasets()
    with open(datasets / "coil100" / "manifest.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    outside = sorted({r["object_id"] for r in rows})[8]
    return {
        int(r["view_or_role"].split(":")[1]): datasets / "coil100" / r["path"]
        for r in rows
        if r["object_id"] == outside
    }


def _feedback_count(verdict: str, outcome: str) -> float:
    value = REGISTRY.get_sample_value(
        "roboeye_feedback_records_total", {"verdict": verdict, "outcome": outcome}
    )
    return value or 0.0


class Stack:
    def __init__(self, root: Path, dsn: str) -> None:
        self.reranker = rerank_server.create_server(RerankConfig(root, admin=AdminConfig()))
        self.embed_gate = embed_gate_server.create_server(
            EmbedGateConfig(root, f"127.0.0.1:{self.reranker.port}", admin=AdminConfig(), feedback_store=dsn)
        )
        self.admin_target = f"127.0.0.1:{self.embed_gate.admin_port}"
        self.channel = grpc.insecure_channel(self.admin_target)
        self.admin = pb_grpc.AdminStub(self.channel)
        self.identifier = IdentifierClient(f"127.0.0.1:{self.embed_gate.port}")

    def reload(self) -> None:
        for port in (self.reranker.admin_port, self.embed_gate.admin_port):
            with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
                assert pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(), timeout=60).changed

    def close(self) -> None:
        self.identifier.close()
        self.channel.close()
        self.embed_gate.stop(0)
        self.reranker.stop(0)


@pytest.fixture
def root(coil_root, tmp_path) -> Path:
    """A copy of the coil publish root: the loop publishes into it."""
    copy = tmp_path / "root"
    shutil.copytree(coil_root, copy)
    return copy


@pytest.fixture
def stack(root, tmp_path):
    stack = Stack(root, f"sqlite:///{tmp_path / 'feedback.db'}")
    yield stack
    stack.close()


def _status(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as error:
        call()
    return error.value.code(), error.value.details()


def test_an_unknown_item_is_learned_from_the_exception_station(stack, root, tmp_path, coil_protocol, capsys):
    photos = _new_object_photos()
    probe = photos[30].read_bytes()  # not among the photos recorded below
    before = stack.identifier.identify(IdentifyRequest(views=[probe], policy=RerankPolicy.NEVER))
    assert before.matches[0].item_id != NEW_ITEM  # the catalog lacks it: never identified as itself
    # the station records it as a new item, 4 photos in two records (a record holds up to 3 views)
    for poses in ((0, 90, 180), (270,)):
        views = [photos[p].read_bytes() for p in poses]
        response = stack.admin.RecordFeedback(
            pb.FeedbackRequest(
                views=views,
                catalog_version=before.catalog_version,
                answered_item_ids=[m.item_id for m in before.matches],
                verdict=pb.VERDICT_NOT_IN_CATALOG,
                true_item_id=NEW_ITEM,
                new_item=True,
                station_id="station-1",
            ),
            timeout=30,
        )
        assert response.created and response.record_id > 0
    # a wrong IDENTIFIED answer of a known item, fed back from a shell, shows in the precision counters
    query = read_queries_csv(coil_protocol[2])[0]
    wrong = "obj003" if query.item_id != "obj003" else "obj004"
    right_before, wrong_before = (
        _feedback_count("identified", "right"),
        _feedback_count("identified", "wrong"),
    )
    args = ["feedback", "record", "--admin", stack.admin_target, "--views", str(query.images[0])]
    args += ["--true-item", query.item_id, "--answered", wrong, query.item_id, "--verdict", "identified"]
    assert cli.main([*args, "--confidence", "0.995", "--station", "station-2"]) == 0
    assert "recorded: feedback record 3" in capsys.readouterr().out
    assert _feedback_count("identified", "wrong") == wrong_before + 1
    assert _feedback_count("identified", "right") == right_before
    assert _feedback_count("not_in_catalog", "wrong") >= 2
    # export, then index add and the services' reload
    out = tmp_path / "export"
    assert (
        cli.main(
            ["feedback", "export", "--store", f"sqlite:///{tmp_path / 'feedback.db'}", "--out", str(out)]
        )
        == 0
    )
    with open(out / "catalog_additions.csv", newline="") as handle:
        additions = list(csv.DictReader(handle))
    assert [r["item_id"] for r in additions] == [NEW_ITEM] * 4
    assert all((out / r["image"]).is_file() for r in additions)
    labelled = read_queries_csv(out / "queries_feedback.csv")
    assert [(q.query_id, q.item_id) for q in labelled] == [("feedback-3", query.item_id)]
    assert labelled[0].images[0].read_bytes() == query.images[0].read_bytes()
    assert (
        cli.main(["index", "add", "--bundle", str(root), "--catalog", str(out / "catalog_additions.csv")])
        == 0
    )
    stack.reload()
    after = stack.identifier.identify(IdentifyRequest(views=[probe], policy=RerankPolicy.NEVER))
    assert after.catalog_version != before.catalog_version
    assert after.matches[0].item_id == NEW_ITEM
    info = stack.identifier.catalog_info()
    assert info.item_count == 9 and info.reference_count == 36


def test_gate_train_takes_the_exported_queries(root, tmp_path, coil_protocol):
    """queries_feedback.csv is a calibration CSV as gate train reads it."""
    from indexer.feedback_export import export_feedback
    from roboeye.answers import Verdict
    from roboeye.bundle import resolve_bundle
    from roboeye.feedback import AnswerSeen, Feedback, open_store, record_feedback

    store = open_store(f"sqlite:///{tmp_path / 'feedback.db'}")
    version = resolve_bundle(root).name
    for query in read_queries_csv(coil_protocol[1]):  # the training photos, fed back as station answers
        answer = AnswerSeen(version, ("obj002",), Verdict.AMBIGUOUS, 0.5)
        views = tuple(p.read_bytes() for p in query.images)
        record_feedback(store, Feedback(views, answer, query.item_id, False, "station-1"))
    export_feedback(store, tmp_path / "export")
    queries = str(tmp_path / "export" / "queries_feedback.csv")
    assert cli.main(["gate", "train", "--bundle", str(root), "--queries", queries, "--stage"]) == 0
    assert (root / "STAGED").is_file()


def test_bad_feedback_gets_a_clear_status_and_writes_nothing(stack, coil_protocol, tmp_path):
    query = read_queries_csv(coil_protocol[2])[0]
    good = pb.FeedbackRequest(
        views=[query.images[0].read_bytes()], true_item_id=query.item_id, station_id="station-1"
    )
    stack.admin.RecordFeedback(good, timeout=30)
    dsn = f"sqlite:///{tmp_path / 'feedback.db'}"
    before = row_counts(dsn)
    cases = [
        ({"views": [b"\xff" * (8 * 1024 * 1024 + 1)]}, grpc.StatusCode.INVALID_ARGUMENT, "at most 8388608"),
        ({"catalog_version": "20990101T000000Z-abcdef"}, grpc.StatusCode.NOT_FOUND, "not under this service"),
        ({"true_item_id": "../obj002"}, grpc.StatusCode.INVALID_ARGUMENT, "path character"),
        ({"station_id": "a/b"}, grpc.StatusCode.INVALID_ARGUMENT, "station_id 'a/b' contains a path"),
        ({"true_item_id": "obj999"}, grpc.StatusCode.INVALID_ARGUMENT, "record it as a new item"),
        ({"views": []}, grpc.StatusCode.INVALID_ARGUMENT, "no views"),
    ]
    for change, code, message in cases:
        request = pb.FeedbackRequest()
        request.CopyFrom(good)
        for name, value in change.items():
            if isinstance(value, list):
                del getattr(request, name)[:]
                getattr(request, name).extend(value)
            else:
                setattr(request, name, value)
        got, details = _status(lambda request=request: stack.admin.RecordFeedback(request, timeout=30))
        assert (got, message in details) == (code, True), (change.keys(), got, details)
    assert row_counts(dsn) == before


def test_a_store_that_is_down_is_unavailable_and_identify_goes_on(root, tmp_path, coil_protocol):
    stack = Stack(root, f"sqlite:///{tmp_path / 'no-such-folder' / 'feedback.db'}")
    try:
        query = read_queries_csv(coil_protocol[2])[0]
        request = pb.FeedbackRequest(
            views=[query.images[0].read_bytes()], true_item_id=query.item_id, station_id="station-1"
        )
        code, details = _status(lambda: stack.admin.RecordFeedback(request, timeout=30))
        assert code == grpc.StatusCode.UNAVAILABLE and "feedback store" in details
        answer = stack.identifier.identify(
            IdentifyRequest(views=[query.images[0].read_bytes()], policy=RerankPolicy.ALWAYS)
        )
        assert answer.matches and not answer.degraded
    finally:
        stack.close()


def test_feedback_needs_the_admin_listener_and_a_store(root):
    with pytest.raises(ValueError, match="needs the Admin listener"):
        EmbedGateConfig(root, "127.0.0.1:1", feedback_store="sqlite:///x.db")
    reranker = rerank_server.create_server(RerankConfig(root, admin=AdminConfig()))
    try:
        with grpc.insecure_channel(f"127.0.0.1:{reranker.admin_port}") as channel:
            code, details = _status(
                lambda: pb_grpc.AdminStub(channel).RecordFeedback(pb.FeedbackRequest(), timeout=10)
            )
        assert code == grpc.StatusCode.UNIMPLEMENTED and "--feedback-store" in details
    finally:
        reranker.stop(0)


def test_an_exception_station_may_record_feedback_over_mutual_tls_and_nothing_else(
    root, tmp_path, coil_protocol, capsys
):
    from certs import certificates

    from services.common.tls import ServerTls

    certs = certificates(tmp_path, ("server", "station", "operator", "intruder"))
    tls = ServerTls(certs["server.pem"], certs["server.key"], certs["ca.pem"])
    admin = AdminConfig("127.0.0.1:0", tls, allow_clients=("operator",), feedback_clients=("station",))
    dsn = f"sqlite:///{tmp_path / 'feedback.db'}"
    embed_gate = embed_gate_server.create_server(
        EmbedGateConfig(root, "127.0.0.1:1", admin=admin, feedback_store=dsn)
    )
    target = f"127.0.0.1:{embed_gate.admin_port}"
    query = read_queries_csv(coil_protocol[2])[0]

    def record(name: str) -> int:
        return cli.main(
            [
                "feedback",
                "record",
                "--admin",
                target,
                "--views",
                str(query.images[0]),
                "--true-item",
                query.item_id,
            ]
            + [
                "--ca",
                str(certs["ca.pem"]),
                "--cert",
                str(certs[f"{name}.pem"]),
                "--key",
                str(certs[f"{name}.key"]),
            ]
            + ["--server-name", "localhost"]
        )

    def reload(name: str) -> grpc.StatusCode:
        credentials = grpc.ssl_channel_credentials(
            certs["ca.pem"].read_bytes(), certs[f"{name}.key"].read_bytes(), certs[f"{name}.pem"].read_bytes()
        )
        options = [("grpc.ssl_target_name_override", "localhost")]
        with grpc.secure_channel(target, credentials, options) as channel:
            try:
                pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(), timeout=30)
                return grpc.StatusCode.OK
            except grpc.RpcError as error:
                return error.code()

    try:
        assert record("station") == 0 and "recorded: feedback record 1" in capsys.readouterr().out
        assert record("operator") == 0  # Admin's own clients may record too
        assert record("intruder") == 1  # another certificate of the same CA
        assert capsys.readouterr().err.startswith("roboeye: PERMISSION_DENIED")
        assert reload("station") == grpc.StatusCode.PERMISSION_DENIED  # a station cannot switch catalogs
        assert reload("operator") == grpc.StatusCode.OK
        assert row_counts(dsn)["feedback_records"] == 2
    finally:
        embed_gate.stop(0)


def test_the_feedback_client_loads_no_model_code():
    """``roboeye feedback record`` runs at a station: no cv2, FAISS or torch to import."""
    import subprocess
    import sys

    probe = (
        "import sys, roboeye_cli.feedback, services.common.admin_client, roboeye.feedback; "
        "print(sorted(m for m in ('torch', 'faiss', 'cv2') if m in sys.modules))"
    )
    run = subprocess.run(
        [sys.executable, "-c", probe], cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_every_acknowledged_rpc_survives_a_kill_9_of_the_server(coil_root, coil_protocol, store_dsn):
    """A burst of RecordFeedback calls into a ``roboeye serve embed-gate`` process, killed with SIGKILL:
    every call answered OK is in the store, whole (on SQLite and on PostgreSQL)."""
    import signal
    import socket
    import threading
    import time

    from roboeye.feedback import open_store
    from services.testing import ServiceProcess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        admin_port = s.getsockname()[1]
    server = ServiceProcess(
        "embed-gate",
        ["embed-gate", "--bundle", str(coil_root), "--reranker", "127.0.0.1:1"]
        + ["--admin-port", str(admin_port), "--feedback-store", store_dsn],
    )
    query = read_queries_csv(coil_protocol[2])[0]
    views = [p.read_bytes() for p in query.images]
    acknowledged, refused = [], []

    def burst() -> None:  # calls back to back until the server is gone
        with grpc.insecure_channel(f"127.0.0.1:{admin_port}") as channel:
            admin = pb_grpc.AdminStub(channel)
            for i in range(10_000):
                request = pb.FeedbackRequest(
                    views=views, true_item_id=query.item_id, station_id="burst", request_id=f"burst-{i}"
                )
                try:
                    acknowledged.append(admin.RecordFeedback(request, timeout=5).record_id)
                except grpc.RpcError as error:
                    refused.append(error.code())
                    return

    try:
        server.wait_serving()
        caller = threading.Thread(target=burst)
        caller.start()
        while len(acknowledged) < 15 and caller.is_alive():
            time.sleep(0.001)
        time.sleep(0.003)  # a call in flight, most likely
        server.process.send_signal(signal.SIGKILL)
        caller.join(30)
    finally:
        server.process.kill()
        server.process.wait()
    assert server.process.returncode == -signal.SIGKILL and len(acknowledged) >= 15
    assert refused in ([grpc.StatusCode.UNAVAILABLE], [grpc.StatusCode.DEADLINE_EXCEEDED])
    records = open_store(store_dsn).records()  # raises if a record lacks a view
    assert set(acknowledged) <= {r.record_id for r in records}
    assert len(records) - len(acknowledged) <= 1


def test_the_cli_offers_every_verdict_and_no_other():
    from roboeye.answers import Verdict
    from roboeye_cli.feedback import VERDICTS  # spelled out: the CLI's parser imports no numpy

    assert VERDICTS == tuple(v.value for v in Verdict)
