"""Wire compatibility of the verdict fields: clients and servers built from the previous proto
(``tests/fixtures/roboeye_v1_1c6393a.proto``, the contract before confidence and verdicts) and from the
current one understand each other. The old stubs are generated into a temporary folder and run in a
subprocess (one process cannot hold two definitions of ``roboeye.v1``)."""

import base64
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from grpc_tools import protoc

from indexer.csv_files import read_queries_csv
from roboeye.answers import Ambiguity, Identification, Match, StageTimings, Verdict
from roboeye.v1 import roboeye_pb2 as pb
from services.common import convert
from services.embed_gate import server as embed_gate_server
from services.embed_gate.server import EmbedGateConfig
from services.geometric_rerank import server as rerank_server
from services.geometric_rerank.server import RerankConfig

OLD_PROTO = Path(__file__).parent / "fixtures" / "roboeye_v1_1c6393a.proto"

OLD_SIDE = """
import base64, json, sys
sys.path.insert(0, sys.argv[1])
from roboeye.v1 import roboeye_pb2 as pb, roboeye_pb2_grpc as pb_grpc
assert not hasattr(pb, "Verdict"), "these are not the old stubs"
job = json.load(sys.stdin)
response = pb.IdentifyResponse.FromString(base64.b64decode(job["response"]))
request = pb.IdentifyRequest.FromString(base64.b64decode(job["request"]))
out = {
    "response": {"items": [m.item_id for m in response.matches], "version": response.catalog_version,
                 "reranked": response.reranked, "gate": response.gate_probability},
    "request": {"views": len(request.views), "top_k": request.top_k, "policy": request.rerank_policy},
    "old_request": base64.b64encode(pb.IdentifyRequest(views=[b"abc"], candidate_item_ids=["x"], top_k=3,
        rerank_policy=pb.RERANK_POLICY_NEVER).SerializeToString()).decode(),
    "old_response": base64.b64encode(pb.IdentifyResponse(matches=[pb.Match(item_id="a", score=0.5)],
        catalog_version="v1").SerializeToString()).decode(),
}
if job.get("target"):
    import grpc
    with grpc.insecure_channel(job["target"]) as channel:
        stub = pb_grpc.IdentifierStub(channel)
        views = [base64.b64decode(v) for v in job["views"]]
        answer = stub.Identify(pb.IdentifyRequest(views=views, top_k=3), timeout=60)
        info = stub.CatalogInfo(pb.CatalogInfoRequest(), timeout=10)
        out["live"] = {"items": [m.item_id for m in answer.matches], "version": answer.catalog_version,
                       "info_version": info.catalog_version}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def old_stubs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("old_proto")
    source = root / "proto" / "roboeye" / "v1" / "roboeye.proto"
    source.parent.mkdir(parents=True)
    shutil.copy(OLD_PROTO, source)
    out = root / "stubs"
    (out / "roboeye" / "v1").mkdir(parents=True)
    for package in (out / "roboeye", out / "roboeye" / "v1"):
        (package / "__init__.py").write_text("")
    code = protoc.main(
        ["protoc", f"-I{root / 'proto'}", f"--python_out={out}", f"--grpc_python_out={out}", str(source)]
    )
    assert code == 0, "protoc could not compile the previous proto"
    return out


def run_old_side(stubs: Path, job: dict) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", OLD_SIDE, str(stubs)],
        input=json.dumps(job),
        capture_output=True,
        text=True,
        cwd=stubs.parent,  # not the repository, whose roboeye package holds the new stubs
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _new_answer() -> Identification:
    return Identification(
        matches=[Match("a", 0.9, 0.8, 0.7, 1, "ref-a"), Match("b", 0.4, 0.6, None, 2, "ref-b")],
        reranked=True,
        gate_probability=0.25,
        degraded=False,
        degraded_reason="",
        catalog_version="v2",
        timings=StageTimings(total_seconds=0.1),
        embedding=np.zeros(0, np.float32),
        ranking_2d=["a", "b"],
        scores_2d=[0.8, 0.6],
        verdict=Verdict.AMBIGUOUS,
        confidence=0.62,
        confidence_threshold=0.97,
        ambiguous_item_ids=["a", "b"],
        ambiguity=Ambiguity.CANDIDATES,
    )


def _new_request_bytes() -> bytes:
    request = pb.IdentifyRequest(views=[b"v1", b"v2"], top_k=4, rerank_policy=pb.RERANK_POLICY_ALWAYS)
    request.min_confidence = 0.5
    return request.SerializeToString()


def test_old_and_new_messages_understand_each_other(old_stubs):
    new_response = convert.to_proto_identification(_new_answer()).SerializeToString()
    old = run_old_side(
        old_stubs,
        {
            "response": base64.b64encode(new_response).decode(),
            "request": base64.b64encode(_new_request_bytes()).decode(),
        },
    )
    # an old client reads a new answer's ranking and ignores the verdict fields
    assert old["response"] == {"items": ["a", "b"], "version": "v2", "reranked": True, "gate": 0.25}
    # an old server reads a new request (min_confidence set) as before
    assert old["request"] == {"views": 2, "top_k": 4, "policy": pb.RERANK_POLICY_ALWAYS}
    # a new server reads an old request: no min_confidence, so the bundle's operating point
    request = convert.from_proto_identify_request(
        pb.IdentifyRequest.FromString(base64.b64decode(old["old_request"])), 1.0
    )
    assert (request.views, request.candidate_item_ids, request.top_k) == ([b"abc"], ["x"], 3)
    assert request.policy.value == "never" and request.min_confidence is None
    # a new client reads an old server's answer: verdict UNSPECIFIED, no confidence
    answer = convert.from_proto_identification(
        pb.IdentifyResponse.FromString(base64.b64decode(old["old_response"]))
    )
    assert (
        answer.verdict is Verdict.UNSPECIFIED
        and answer.confidence is None
        and answer.ambiguous_item_ids == []
        and answer.ambiguity is Ambiguity.UNSPECIFIED
    )
    assert [m.item_id for m in answer.matches] == ["a"] and answer.catalog_version == "v1"


def test_new_messages_round_trip_the_verdict():
    message = pb.IdentifyResponse.FromString(
        convert.to_proto_identification(_new_answer()).SerializeToString()
    )
    assert message.verdict == pb.VERDICT_AMBIGUOUS and list(message.ambiguous_item_ids) == ["a", "b"]
    back = convert.from_proto_identification(message)
    assert back.verdict is Verdict.AMBIGUOUS and back.confidence == pytest.approx(0.62)
    assert back.confidence_threshold == pytest.approx(0.97) and back.ambiguity is Ambiguity.CANDIDATES
    message.ambiguity = 7  # a reason a newer server gives
    assert convert.from_proto_identification(message).ambiguity is Ambiguity.UNSPECIFIED
    request = convert.from_proto_identify_request(pb.IdentifyRequest.FromString(_new_request_bytes()), 1.0)
    assert request.min_confidence == pytest.approx(0.5)


def test_an_old_client_identifies_through_the_new_server(old_stubs, coil_root, coil_protocol):
    reranker = rerank_server.create_server(RerankConfig(coil_root))
    embed_gate = embed_gate_server.create_server(EmbedGateConfig(coil_root, f"127.0.0.1:{reranker.port}"))
    try:
        query = read_queries_csv(coil_protocol[2])[0]
        views = [base64.b64encode(p.read_bytes()).decode() for p in query.images]
        new_response = convert.to_proto_identification(_new_answer()).SerializeToString()
        job = {
            "response": base64.b64encode(new_response).decode(),
            "request": base64.b64encode(_new_request_bytes()).decode(),
            "target": f"127.0.0.1:{embed_gate.port}",
            "views": views,
        }
        live = run_old_side(old_stubs, job)["live"]
        assert len(live["items"]) == 3 and live["version"] == live["info_version"] != ""
    finally:
        embed_gate.stop(0)
        reranker.stop(0)
