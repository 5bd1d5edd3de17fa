"""Static checks of what no tool here can run: Dockerfiles (no Docker engine), compose.yaml (no compose
plugin), the Grafana dashboard (no Grafana); their queries are cross-checked against the metrics
services/common/metrics.py exports."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from deploy_helpers import DEPLOY, REPO, require_module
from prometheus_client import Counter, Gauge, Histogram

from roboeye_cli.main import build_parser
from services.common import metrics
from services.common.healthcheck import main as healthcheck_main

# The two service images; the Ray image of the re-index addon is checked in test_deploy_rayjob.py.
DOCKERFILES = [DEPLOY / "docker" / f"{name}.Dockerfile" for name in ("embed-gate", "reranker")]


def exported_metrics() -> dict[str, set[str]]:
    """Every series name the services export, with its label names."""
    names: dict[str, set[str]] = {}
    for value in vars(metrics).values():
        if isinstance(value, Histogram):
            labels = set(value._labelnames)
            names.update({f"{value._name}_bucket": labels | {"le"}, f"{value._name}_sum": labels})
            names[f"{value._name}_count"] = labels
        elif isinstance(value, Counter):
            names[f"{value._name}_total"] = set(value._labelnames)
        elif isinstance(value, Gauge):
            names[value._name] = set(value._labelnames)
    return names


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    text = re.sub(
        r"\\\n", " ", "\n".join(s for s in path.read_text().splitlines() if not s.lstrip().startswith("#"))
    )
    return [(m.group(1).upper(), m.group(2).strip()) for m in re.finditer(r"^\s*(\w+)\s+(.*)$", text, re.M)]


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_is_multistage_nonroot_pinned_with_health_and_volumes(path: Path):
    steps = instructions(path)
    args = {a.split("=", 1)[0]: a.split("=", 1)[1] for i, a in steps if i == "ARG" and "=" in a}
    stages = [a for i, a in steps if i == "FROM"]
    assert len(stages) >= 2, "multi-stage: build tools stay in the build stage"
    for stage in stages:
        image = stage.split()[0]
        image = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], image)
        assert re.fullmatch(r"[\w./-]+:[\w.-]+", image), f"unpinned or malformed base image {image}"
        assert not image.endswith(":latest")
    final = steps[max(i for i, (ins, _) in enumerate(steps) if ins == "FROM") :]
    users = [a for i, a in final if i == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), "the final stage runs as a non-root user"
    assert all(not re.search(r"https?://", a) for i, a in steps if i == "ADD"), "no ADD of URLs"
    final_runs = " ".join(a for i, a in final if i == "RUN")
    for tool in ("build-essential", "gcc", "g++", "git", "grpcio-tools"):
        assert not re.search(rf"install[^&]*\b{re.escape(tool)}\b", final_runs), f"{tool} in the final stage"
    assert "--no-install-recommends" in final_runs and "rm -rf /var/lib/apt/lists" in final_runs
    (health,) = [a for i, a in final if i == "HEALTHCHECK"]
    command = json.loads(health.split("CMD", 1)[1])
    assert command[:3] == ["python", "-m", "services.common.healthcheck"]
    (volumes,) = [a for i, a in final if i == "VOLUME"]
    assert set(json.loads(volumes)) == {"/catalog", "/models"}
    assert not [a for i, a in steps if i == "COPY" and re.search(r"\b(demo|catalog|\.pt|\.faiss)\b", a)]
    entry = json.loads(next(a for i, a in final if i == "ENTRYPOINT"))
    cmd = json.loads(next(a for i, a in final if i == "CMD"))
    parsed = build_parser().parse_args([*entry[1:], *cmd])
    assert parsed.host == "0.0.0.0" and str(parsed.bundle) == "/catalog"
    assert parsed.port == int(command[command.index("--port") + 1]), "HEALTHCHECK probes the served port"
    expected = {"embed-gate": "roboeye.v1.Identifier", "reranker": "roboeye.v1.Reranker"}[path.stem]
    assert command[command.index("--service") + 1] == expected
    if path.stem == "embed-gate":
        assert "whl/cpu" in args["TORCH_INDEX"] and args["TORCH_VERSION"] == "2.13.0"
    else:
        assert "cuda" in args["CUDA_IMAGE"] and "whl/cu" in args["TORCH_INDEX"]
    assert (path.parent / f"{path.name}.dockerignore").is_file()


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_builds_the_stubs_with_the_package(path: Path):
    """`pip install .` runs setup.py's build hook: the build inputs are copied, the stubs never are."""
    steps = instructions(path)
    copied = " ".join(a for i, a in steps if i == "COPY")
    for name in ("pyproject.toml", "setup.py", "MANIFEST.in", "proto/"):
        assert name in copied, f"{name} is not copied into the build stage"
    allowed = (path.parent / f"{path.name}.dockerignore").read_text().splitlines()
    assert {"!pyproject.toml", "!setup.py", "!MANIFEST.in", "!proto/", "roboeye/v1/"} <= set(allowed)
    runs = " ".join(a for i, a in steps if i == "RUN")
    assert "pip install ." in runs and "grpc_tools.protoc" not in runs


def test_compose_stack_is_consistent():
    yaml = require_module("yaml")
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = compose["services"]
    assert {"catalog-init", "reranker", "embed-gate", "prometheus", "grafana"} <= services.keys()
    for name in ("reranker", "embed-gate"):
        service = services[name]
        entry = service.get("entrypoint") or ["roboeye", "serve", "embed-gate"]
        parsed = build_parser().parse_args([*entry[1:], *service["command"]])
        assert parsed.metrics_port == 9100 and parsed.host == "0.0.0.0"
        assert service["depends_on"]["catalog-init"]["condition"] == "service_completed_successfully"
        assert "catalog:/catalog:ro" in service["volumes"]
        assert int(service["stop_grace_period"].rstrip("s")) > parsed.drain_seconds + parsed.grace_seconds
    eg = build_parser().parse_args(["serve", "embed-gate", *services["embed-gate"]["command"]])
    assert eg.reranker == "reranker:50052"
    prom_config = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    targets = {j["job_name"]: j["static_configs"][0]["targets"] for j in prom_config["scrape_configs"]}
    assert targets["roboeye-embed-gate"] == ["embed-gate:9100"] and targets["roboeye-reranker"] == [
        "reranker:9100"
    ]
    for service in services.values():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (DEPLOY / source).exists(), f"compose mounts missing {source}"
        if "build" in service:
            assert (DEPLOY / service["build"]["context"] / service["build"]["dockerfile"]).is_file()
    for image in (services["prometheus"]["image"], services["grafana"]["image"]):
        assert re.fullmatch(r"[\w./-]+:v?\d+\.\d+\.\d+", image), image
    # a plaintext stack on loopback: published ports bind 127.0.0.1, the re-ranker publishes none,
    # no TLS or Admin flags (deploy/README.md, "Local: docker compose")
    for name, service in services.items():
        for port in service.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port} beyond loopback"
    assert not services["reranker"].get("ports")
    for name in ("reranker", "embed-gate"):
        assert not [a for a in services[name]["command"] if a.startswith(("--tls", "--reranker-", "--admin"))]


def test_grafana_provisioning_points_at_the_dashboard():
    yaml = require_module("yaml")
    provisioning = DEPLOY / "grafana" / "provisioning"
    (provider,) = yaml.safe_load((provisioning / "dashboards" / "roboeye.yaml").read_text())["providers"]
    (source,) = yaml.safe_load((provisioning / "datasources" / "prometheus.yaml").read_text())["datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    mounts = dict(v.split(":")[:2] for v in compose["services"]["grafana"]["volumes"])
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]


PROMQL_WORDS = {
    "sum", "rate", "increase", "histogram_quantile", "by", "without", "max", "min", "avg", "count",
    "scalar", "time", "vector", "clamp_min", "or", "and", "unless", "ignoring", "group_left", "on",
    "label_values", "le",
}  # fmt: skip


def metric_references(expr: str) -> list[tuple[str, set[str]]]:
    """(metric name, label names in its selector) for every metric a PromQL expression names."""
    expr = re.sub(r'"[^"]*"', '""', expr)
    expr = re.sub(r"\b(by|without|ignoring|on|group_left|group_right)\s*\([^)]*\)", " ", expr)
    expr = re.sub(r"\[[^\]]*\]", "", expr)  # range durations such as [5m]
    found = []
    for match in re.finditer(r"\b([a-zA-Z_][a-zA-Z0-9_:]*)\b(\{[^}]*\})?", expr):
        name, selector = match.group(1), match.group(2) or ""
        if name in PROMQL_WORDS or (not selector and re.match(r"\s*\(", expr[match.end() :])):
            continue  # an operator, or a function / aggregation call
        if re.fullmatch(r"\d.*|e\d+", name) or expr[max(match.start() - 1, 0)] in "0123456789.":
            continue  # part of a number such as 1e-9
        found.append((name, set(re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", selector))))
    return found


def test_dashboard_structure_and_queries_use_exported_metrics():
    dashboard = json.loads((DEPLOY / "grafana" / "dashboards" / "roboeye.json").read_text())
    assert dashboard["uid"] and dashboard["title"] and dashboard["schemaVersion"] >= 36
    exported = exported_metrics()
    ids, titles, used = set(), [], set()
    for panel in dashboard["panels"]:
        assert panel["id"] not in ids
        ids.add(panel["id"])
        titles.append(panel["title"])
        assert panel["type"] in ("timeseries", "stat", "table", "gauge", "bargauge")
        assert (
            set(panel["gridPos"]) == {"x", "y", "w", "h"}
            and panel["gridPos"]["x"] + panel["gridPos"]["w"] <= 24
        )
        assert panel["datasource"]["type"] == "prometheus"
        assert panel["targets"], f"{panel['title']} has no query"
        for target in panel["targets"]:
            references = metric_references(target["expr"])
            assert references, f"{panel['title']}: {target['expr']} names no metric"
            for name, labels in references:
                if name == "up":
                    continue
                assert name in exported, f"{panel['title']}: {name} is not exported by the services"
                assert labels <= exported[name] | {"job", "instance"}, f"{panel['title']}: {name} {labels}"
                used.add(name)
    assert {
        "roboeye_stage_seconds_bucket",
        "grpc_server_handled_total",
        "roboeye_gate_decisions_total",
        "roboeye_degraded_answers_total",
        "roboeye_batch_size_bucket",
        "roboeye_queue_depth",
        "roboeye_catalog_info",
        "roboeye_verdicts_total",
    } <= used
    assert any("histogram_quantile" in t["expr"] and "roboeye_stage_seconds_bucket" in t["expr"]
               for p in dashboard["panels"] for t in p["targets"])  # fmt: skip
    variables = {v["name"] for v in dashboard["templating"]["list"]}
    for panel in dashboard["panels"]:
        for target in panel["targets"]:
            for var in re.findall(r"\$(\w+)", target["expr"]):
                assert var.startswith("__") or var in variables, f"undefined variable ${var}"


def test_alert_rules_use_exported_metrics():
    yaml = require_module("yaml")
    exported = exported_metrics()
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())
    recorded = {r["record"] for g in rules["groups"] for r in g["rules"] if "record" in r}
    alerts = [r for g in rules["groups"] for r in g["rules"] if "alert" in r]
    assert {a["alert"] for a in alerts} >= {
        "RoboEyeIdentifyLatencyP99High",
        "RoboEyeDegradedAnswersHigh",
        "RoboEyeErrorRateHigh",
        "RoboEyeRerankerUnavailable",
        "RoboEyeCatalogStale",
        "RoboEyeCallsRejected",
    }
    for rule in rules["groups"][0]["rules"] + alerts:
        for name, labels in metric_references(rule["expr"]):
            if name in ("up", *recorded):
                continue
            assert name in exported, f"{rule.get('alert', rule.get('record'))}: {name} not exported"
            assert labels <= exported[name] | {"job", "instance"}, f"{name} {labels}"
        if "alert" in rule:
            assert rule["labels"]["severity"] in ("warning", "critical")
            assert rule["annotations"]["summary"] and rule["annotations"]["description"]


def test_healthcheck_exit_codes(capsys):
    assert healthcheck_main(["--port", "1", "--timeout", "0.5"]) == 2
    assert "UNAVAILABLE" in capsys.readouterr().err
    assert healthcheck_main(["--bogus"]) == 1
    # TLS options the probe cannot use are bad arguments, never an abort in gRPC's core
    ca = REPO / "pyproject.toml"  # any readable file: the probe fails before it is parsed as PEM
    assert healthcheck_main(["--port", "1", "--tls-ca", str(ca), "--tls-key", str(ca)]) == 1
    assert "needs both cert and key" in capsys.readouterr().err
    assert healthcheck_main(["--port", "1", "--tls-ca", str(REPO / "missing.pem")]) == 1
    assert healthcheck_main(["--port", "1", "--tls-cert", str(ca)]) == 1
    assert "need --tls-ca" in capsys.readouterr().err
    assert (REPO / "services" / "common" / "healthcheck.py").is_file()
