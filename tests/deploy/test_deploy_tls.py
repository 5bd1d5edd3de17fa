"""The manifests' mutual TLS run for real: certificates shaped like the rendered cert-manager Certificates
(same names, usages and Secret layout, made with openssl), both services started with the manifests'
flags, the re-ranker's exec probes run as the kubelet would, one Identify re-ranked through mTLS, and
the allow-list refusing another certificate of the same CA."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest
from deploy_helpers import DEPLOY
from grpc_health.v1 import health_pb2, health_pb2_grpc
from manifests_helpers import by_kind, container_env, expand, render

from indexer.csv_files import read_queries_csv
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.testing import ServiceProcess

USAGES = {"server auth": "serverAuth", "client auth": "clientAuth"}
DROPPED = ("--port=", "--metrics-port=", "--watch-seconds=", "--host=", "--bundle=")


def _openssl(folder: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder, timeout=60)


def _issue(folder: Path, name: str, dns: list[str], usages: list[str]) -> Path:
    """A leaf of the CA in ``folder`` as cert-manager stores it: NAME/tls.crt, tls.key, ca.crt."""
    out = folder / name
    out.mkdir()
    eku = ",".join(USAGES[u] for u in usages if u in USAGES)
    (out / "ext").write_text(
        f"subjectAltName={','.join(f'DNS:{d}' for d in dns)}\nextendedKeyUsage={eku}\n"
        "keyUsage=digitalSignature,keyEncipherment\n"
    )
    _openssl(out, "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "tls.key", "-out", "tls.csr", "-subj", f"/CN={dns[0]}")  # fmt: skip
    _openssl(out, "x509", "-req", "-in", "tls.csr", "-CA", "../ca.crt", "-CAkey", "../ca.key",
             "-CAcreateserial", "-out", "tls.crt", "-days", "1", "-extfile", "ext")  # fmt: skip
    shutil.copy(folder / "ca.crt", out / "ca.crt")
    return out


def _local(args: list[str], secret: Path, **replace: str) -> list[str]:
    """The manifest's args for a loopback run: /tls -> the Secret folder, cluster-only flags dropped."""
    local = [a.replace("/tls/", f"{secret}/") for a in args if not a.startswith(DROPPED)]
    return [next((f"{f}={v}" for f, v in replace.items() if a.startswith(f + "=")), a) for a in local]


def _probe(command: list[str], secret: Path, port: int) -> subprocess.CompletedProcess:
    command = [a.replace("/tls/", f"{secret}/") for a in command]
    command[command.index("--port") + 1] = str(port)
    return subprocess.run([sys.executable, *command[1:]], capture_output=True, text=True, timeout=30)


def test_manifest_mtls_serves_reranks_probes_and_refuses(coil_root, coil_protocol, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed; it makes the test certificates")
    docs = render(DEPLOY / "k8s" / "overlays" / "prod")
    certificates = {c["metadata"]["name"]: c["spec"] for c in by_kind(docs, "Certificate").values()}
    config_maps = by_kind(docs, "ConfigMap")
    deployments = by_kind(docs, "Deployment")
    containers = {name: d["spec"]["template"]["spec"]["containers"][0] for name, d in deployments.items()}

    ca = certificates["roboeye-ca"]
    _openssl(tmp_path, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "ca.key", "-out", "ca.crt", "-days", "1",
             "-subj", f"/CN={ca['commonName']}")  # fmt: skip
    secrets = {
        name: _issue(tmp_path, spec["secretName"], spec["dnsNames"], spec["usages"])
        for name, spec in certificates.items()
        if not spec.get("isCA")
    }
    intruder = _issue(tmp_path, "intruder", ["roboeye-reindex"], ["client auth"])  # same CA, other name

    rr, eg = containers["roboeye-reranker"], containers["roboeye-embed-gate"]
    rr_args = _local(expand(rr["args"], container_env(rr, config_maps)), secrets["roboeye-reranker"])
    reranker = ServiceProcess("rerank", ["rerank", f"--bundle={coil_root}", "--host=127.0.0.1", *rr_args])
    try:
        port = int(reranker.target.rpartition(":")[2])
        # the kubelet's probes, as written in the manifest (the pod's own certificate)
        deadline = time.monotonic() + 60
        readiness = rr["readinessProbe"]["exec"]["command"]
        while (ready := _probe(readiness, secrets["roboeye-reranker"], port)).returncode:
            assert time.monotonic() < deadline, ready.stderr
            time.sleep(0.5)
        for name in ("startupProbe", "livenessProbe"):
            probe = _probe(rr[name]["exec"]["command"], secrets["roboeye-reranker"], port)
            assert probe.returncode == 0, f"{name}: {probe.stdout}{probe.stderr}"

        eg_args = expand(eg["args"], container_env(eg, config_maps))
        loopback = {"--reranker": reranker.target, "--admin-host": "127.0.0.1", "--admin-port": "0"}
        eg_args = _local(eg_args, secrets["roboeye-embed-gate"], **loopback)
        embed_gate = ServiceProcess(
            "embed-gate", ["embed-gate", f"--bundle={coil_root}", "--host=127.0.0.1", *eg_args]
        )
        try:
            embed_gate.wait_serving()
            (query,) = read_queries_csv(coil_protocol[2])[:1]
            with grpc.insecure_channel(embed_gate.target) as channel:
                answer = pb_grpc.IdentifierStub(channel).Identify(
                    pb.IdentifyRequest(
                        views=[p.read_bytes() for p in query.images],
                        rerank_policy=pb.RERANK_POLICY_ALWAYS,
                    ),
                    timeout=30,
                )
            assert answer.reranked and not answer.degraded, answer.degraded_reason
        finally:
            embed_gate.stop()

        # another certificate of the CA: health yes, Rerank no; no certificate: no handshake
        credentials = grpc.ssl_channel_credentials(
            *((intruder / f).read_bytes() for f in ("ca.crt", "tls.key", "tls.crt"))
        )
        options = [("grpc.ssl_target_name_override", "roboeye-reranker")]
        with grpc.secure_channel(reranker.target, credentials, options) as channel:
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert health.status == health_pb2.HealthCheckResponse.SERVING
            with pytest.raises(grpc.RpcError) as denied:
                pb_grpc.RerankerStub(channel).Rerank(
                    pb.RerankRequest(catalog_version=answer.catalog_version, views=[b"x"], reference_ids=[0]),
                    timeout=10,
                )
            assert denied.value.code() == grpc.StatusCode.PERMISSION_DENIED
        anonymous = grpc.ssl_channel_credentials((intruder / "ca.crt").read_bytes())
        with grpc.secure_channel(reranker.target, anonymous, options) as channel:
            with pytest.raises(grpc.RpcError) as refused:
                health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
            assert refused.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    finally:
        reranker.stop()
