"""Prometheus config and rules checked by the real promtool; a real Prometheus scraping both services
during a short load run, queried over its HTTP API, with every dashboard query evaluated by it."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import pytest
from deploy_helpers import DEPLOY, require_tool

from indexer.csv_files import read_queries_csv
from roboeye.bundle import read_manifest, resolve_bundle
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.testing import ServiceProcess

PROM = DEPLOY / "prometheus"
METRICS_LINE = re.compile(r"metrics on port (\d+)")


def promtool(*args: str, cwd: Path = PROM) -> str:
    tool = require_tool("promtool")
    result = subprocess.run([tool, *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout + result.stderr


def test_promtool_checks_scrape_config_and_rules():
    assert "SUCCESS" in promtool("check", "config", "prometheus.yml")
    assert "SUCCESS" in promtool("check", "rules", "rules.yml")


def test_kubernetes_scrape_config(tmp_path):
    """Debian's Prometheus is built without Kubernetes discovery, so promtool cannot parse
    kubernetes_sd_configs: check everything else (relabelling included) with a file_sd stand-in."""
    text = (PROM / "prometheus-kubernetes.yml").read_text()
    assert "kubernetes_sd_configs:\n      - role: pod\n" in text
    (tmp_path / "targets.json").write_text("[]")
    (tmp_path / "rules.yml").write_text((PROM / "rules.yml").read_text())
    stand_in = text.replace(
        "kubernetes_sd_configs:\n      - role: pod\n", "file_sd_configs:\n      - files: [targets.json]\n"
    )
    (tmp_path / "prometheus.yml").write_text(stand_in)
    assert "SUCCESS" in promtool("check", "config", "prometheus.yml", cwd=tmp_path)


def test_promtool_rule_unit_tests():
    assert "SUCCESS" in promtool("test", "rules", "rules_test.yml")


class MetricsServiceProcess(ServiceProcess):
    """demo_run's ServiceProcess that also reads the /metrics port the service prints first."""

    metrics_port: int

    def _read_target(self) -> str:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if match := METRICS_LINE.search(line):
                self.metrics_port = int(match.group(1))
                break
        return super()._read_target()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def query(base: str, expr: str) -> list[dict]:
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    body = json.load(urllib.request.urlopen(url, timeout=10))
    assert body["status"] == "success", body
    return body["data"]["result"]


def wait_for(base: str, expr: str, timeout: float = 30.0) -> list[dict]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = query(base, expr)
        if result:
            return result
        time.sleep(0.5)
    raise AssertionError(f"no samples for {expr} within {timeout} s")


@pytest.fixture(scope="module")
def live_stack(coil_root, coil_protocol, tmp_path_factory):
    """Both services as `roboeye serve` processes, a real Prometheus scraping them every second."""
    prometheus = require_tool("prometheus")
    workdir = tmp_path_factory.mktemp("prometheus")
    started: list = []
    reranker = MetricsServiceProcess("rerank", ["rerank", "--bundle", str(coil_root), "--metrics-port", "0"])
    started.append(reranker)
    prom = None
    try:
        reranker.wait_serving()
        embed_gate = MetricsServiceProcess(
            "embed-gate",
            ["embed-gate", "--bundle", str(coil_root), "--reranker", reranker.target, "--metrics-port", "0",
             # a feedback store: its counters exist (at 0) for the live-precision panels
             "--admin-port", "0", "--feedback-store", f"sqlite:///{workdir / 'feedback.db'}"],  # fmt: skip
        )
        started.append(embed_gate)
        embed_gate.wait_serving()
        config = (PROM / "prometheus.yml").read_text()
        config = config.replace("scrape_interval: 15s", "scrape_interval: 1s")
        config = config.replace("evaluation_interval: 15s", "evaluation_interval: 1s")
        config = config.replace("scrape_timeout: 10s", "scrape_timeout: 1s")
        config = config.replace("embed-gate:9100", f"127.0.0.1:{embed_gate.metrics_port}")
        config = config.replace("reranker:9100", f"127.0.0.1:{reranker.metrics_port}")
        port = free_port()
        config = config.replace("localhost:9090", f"127.0.0.1:{port}")
        (workdir / "prometheus.yml").write_text(config)
        (workdir / "rules.yml").write_text((PROM / "rules.yml").read_text())
        prom = subprocess.Popen(
            [
                prometheus,
                f"--config.file={workdir / 'prometheus.yml'}",
                f"--storage.tsdb.path={workdir / 'data'}",
                f"--web.listen-address=127.0.0.1:{port}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=open(workdir / "prometheus.log", "w"),  # noqa: SIM115
        )
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if urllib.request.urlopen(f"{base}/-/ready", timeout=2).status == 200:
                    break
            except OSError:
                pass
            assert prom.poll() is None, (workdir / "prometheus.log").read_text()
            assert time.monotonic() < deadline, "Prometheus not ready in 30 s"
            time.sleep(0.3)
        wait_for(base, 'up{job="roboeye-reranker"} == 1')
        wait_for(base, 'up{job="roboeye-embed-gate"} == 1')
        # A short load: re-rank always (both services busy), 2D only, and a few bad requests.
        queries = read_queries_csv(coil_protocol[2])[:6]
        requests = [
            pb.IdentifyRequest(views=[p.read_bytes() for p in q.images], rerank_policy=policy)
            for q in queries
            for policy in (pb.RERANK_POLICY_ALWAYS, pb.RERANK_POLICY_NEVER, pb.RERANK_POLICY_AUTO)
        ]
        requests += [pb.IdentifyRequest(views=[b"not an image"])] * 3
        with grpc.insecure_channel(embed_gate.target) as channel:
            stub = pb_grpc.IdentifierStub(channel)

            def call(request: pb.IdentifyRequest) -> grpc.StatusCode:
                try:
                    stub.Identify(request, timeout=30)
                    return grpc.StatusCode.OK
                except grpc.RpcError as exc:
                    return exc.code()

            with ThreadPoolExecutor(2) as pool:
                codes = list(pool.map(call, requests))
        assert codes.count(grpc.StatusCode.OK) == len(requests) - 3
        assert codes.count(grpc.StatusCode.INVALID_ARGUMENT) == 3
        # Two more scrapes after the load, so rate() over a short window has two samples.
        time.sleep(3)
        yield base, len(requests) - 3, read_manifest(resolve_bundle(coil_root)).version
    finally:
        if prom is not None:
            prom.terminate()
            prom.wait(timeout=30)
        for service in reversed(started):
            service.stop()


def test_prometheus_scrapes_histograms_codes_and_catalog_version(live_stack):
    base, answered, version = live_stack
    total = wait_for(base, 'sum(roboeye_stage_seconds_count{service="embed_gate", stage="total"})')
    assert float(total[0]["value"][1]) == answered
    buckets = query(base, 'roboeye_stage_seconds_bucket{service="embed_gate", stage="rerank"}')
    assert len(buckets) == 14  # 13 bounds + +Inf
    p99 = query(
        base, 'histogram_quantile(0.99, sum by (le) (rate(roboeye_stage_seconds_bucket{stage="total"}[1m])))'
    )
    assert 0 < float(p99[0]["value"][1]) < 30
    handled = query(base, 'sum by (grpc_code) (grpc_server_handled_total{grpc_method="Identify"})')
    assert {r["metric"]["grpc_code"]: float(r["value"][1]) for r in handled} == {
        "OK": answered,
        "INVALID_ARGUMENT": 3,
    }
    reranked = query(
        base, 'sum(grpc_server_handled_total{grpc_service="roboeye.v1.Reranker", grpc_code="OK"})'
    )
    assert float(reranked[0]["value"][1]) >= 6  # the ALWAYS requests at least
    info = query(base, "roboeye_catalog_info")
    assert {(r["metric"]["job"], r["metric"]["service"], r["metric"]["version"]) for r in info} == {
        ("roboeye-embed-gate", "embed_gate", version),
        ("roboeye-reranker", "geometric_rerank", version),
    }
    batches = query(base, "sum by (service) (roboeye_batch_size_count)")
    assert {r["metric"]["service"] for r in batches} == {"embed_gate", "geometric_rerank"}
    assert query(base, "roboeye_queue_depth")
    decisions = query(base, "sum(roboeye_gate_decisions_total)")
    assert float(decisions[0]["value"][1]) == answered


def test_alert_rules_load_and_stay_quiet_on_a_healthy_stack(live_stack):
    base, _, _ = live_stack
    rules = json.load(urllib.request.urlopen(f"{base}/api/v1/rules", timeout=10))["data"]["groups"]
    loaded = {r["name"]: r for g in rules for r in g["rules"]}
    assert "RoboEyeCatalogStale" in loaded and "roboeye:identify_seconds:p99_5m" in loaded
    assert all(r["health"] != "err" for r in loaded.values()), [
        r for r in loaded.values() if r["health"] == "err"
    ]
    firing = json.load(urllib.request.urlopen(f"{base}/api/v1/alerts", timeout=10))["data"]["alerts"]
    assert not [
        a for a in firing if a["labels"]["alertname"] in ("RoboEyeRerankerUnavailable", "RoboEyeCatalogStale")
    ]


def test_every_dashboard_query_evaluates_on_live_data(live_stack):
    base, _, _ = live_stack
    dashboard = json.loads((DEPLOY / "grafana" / "dashboards" / "roboeye.json").read_text())
    empty = []
    for panel in dashboard["panels"]:
        for target in panel["targets"]:
            expr = target["expr"].replace("$__rate_interval", "1m").replace('"$service"', '".*"')
            if not query(base, expr):  # a PromQL error fails inside query()
                empty.append(f"{panel['title']}: {expr}")
    # Nothing degraded or rejected on a healthy run, and no errors other than INVALID_ARGUMENT exist.
    assert all(("degraded" in e or "rejected" in e or "reloads" in e) for e in empty), empty
