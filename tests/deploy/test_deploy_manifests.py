"""Kubernetes manifests rendered by the real kustomize (kubectl kustomize), validated against the
Kubernetes schemas offline (kubernetes-validate), and checked for the properties operators rely on."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from deploy_helpers import DEPLOY, require_module, require_tool

from roboeye.cli import build_parser

OVERLAYS = ["dev", "prod"]
K8S_VERSION = "1.30.0"
HEALTH_NAMES = {"embed-gate": "roboeye.v1.Identifier", "reranker": "roboeye.v1.Reranker"}


def render(path: Path) -> list[dict]:
    yaml = require_module("yaml")
    kubectl = require_tool("kubectl", "kustomize")
    command = (
        [kubectl, "kustomize", str(path)]
        if Path(kubectl).name == "kubectl"
        else [kubectl, "build", str(path)]
    )
    out = subprocess.run(command, check=True, capture_output=True, text=True, timeout=60).stdout
    return [d for d in yaml.safe_load_all(out) if d]


@pytest.fixture(scope="module", params=OVERLAYS)
def rendered(request) -> tuple[str, list[dict]]:
    return request.param, render(DEPLOY / "k8s" / "overlays" / request.param)


def by_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def pod_specs(docs: list[dict]) -> list[tuple[str, dict]]:
    specs = [
        (d["metadata"]["name"], d["spec"]["template"]["spec"]) for d in docs if d["kind"] == "Deployment"
    ]
    specs += [
        (d["metadata"]["name"], d["spec"]["jobTemplate"]["spec"]["template"]["spec"])
        for d in docs
        if d["kind"] == "CronJob"
    ]
    return specs


def test_overlays_validate_against_kubernetes_schemas(rendered):
    kv = require_module("kubernetes_validate")
    name, docs = rendered
    assert len(docs) > 15
    errors = []
    for doc in docs:
        try:
            kv.validate(doc, K8S_VERSION, strict=True)
        except Exception as exc:  # ValidationError / SchemaNotFoundError: report them all at once
            errors.append(f"{doc['kind']}/{doc['metadata']['name']}: {exc}")
    assert not errors, "\n".join(errors)
    assert {d["metadata"].get("namespace") for d in docs if d["kind"] != "Namespace"} == {
        f"roboeye-{name}" if name == "dev" else "roboeye"
    }


def test_base_renders_on_its_own():
    assert by_kind(render(DEPLOY / "k8s" / "base"), "Deployment").keys() == {
        "roboeye-embed-gate",
        "roboeye-reranker",
    }


def _arg_value(args: list[str], flag: str) -> str:
    for arg in args:
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    raise AssertionError(f"{flag} missing from {args}")


def _expand(args: list[str], env: dict[str, str]) -> list[str]:
    def one(arg: str) -> str:
        def sub(match: re.Match) -> str:
            assert match.group(1) in env, f"$({match.group(1)}) is not defined by the ConfigMap or env"
            return env[match.group(1)]

        return re.sub(r"\$\((\w+)\)", sub, arg)

    return [one(a) for a in args]


def _container_env(container: dict, config_maps: dict[str, dict]) -> dict[str, str]:
    env = {}
    for source in container.get("envFrom", []):
        env.update(config_maps[source["configMapRef"]["name"]]["data"])
    env.update({e["name"]: e.get("value", "1") for e in container.get("env", [])})
    return env


def test_every_roboeye_command_parses_with_the_cli(rendered):
    """Flags in the manifests, with the ConfigMap values substituted, are ones `roboeye` accepts."""
    _, docs = rendered
    config_maps = by_kind(docs, "ConfigMap")
    parser = build_parser()
    checked = 0
    for _, spec in pod_specs(docs):
        for container in spec.get("initContainers", []) + spec["containers"]:
            args = _expand(
                container["command"] + container.get("args", []), _container_env(container, config_maps)
            )
            if args[0] == "roboeye":
                parsed = parser.parse_args(args[1:])
                assert parsed.func is not None
                checked += 1
            else:
                assert args[:2] == ["python", "/scripts/publish.py"], args
    assert checked == 4  # embed-gate, rerank, index build, gate train


def test_services_probe_drain_and_resources(rendered):
    name, docs = rendered
    for deployment in by_kind(docs, "Deployment").values():
        component = deployment["metadata"]["labels"]["app.kubernetes.io/component"]
        spec = deployment["spec"]["template"]["spec"]
        (container,) = spec["containers"]
        args = container["args"]
        port = int(_arg_value(args, "--port"))
        assert _arg_value(args, "--host") == "0.0.0.0"
        assert _arg_value(args, "--bundle") == "/catalog"
        assert "--watch-seconds" in " ".join(args)
        for probe in ("readinessProbe", "startupProbe"):
            assert container[probe]["grpc"] == {"port": port, "service": HEALTH_NAMES[component]}, probe
        assert container["livenessProbe"]["grpc"] == {"port": port, "service": ""}
        drain = float(_arg_value(args, "--drain-seconds"))
        grace = float(_arg_value(args, "--grace-seconds"))
        pre_stop = container["lifecycle"]["preStop"]["exec"]["command"]
        assert pre_stop[0] == "sleep" and float(pre_stop[1]) == drain, "preStop must match --drain-seconds"
        assert spec["terminationGracePeriodSeconds"] > float(pre_stop[1]) + drain + grace
        liveness = container["livenessProbe"]
        assert liveness["periodSeconds"] * liveness["failureThreshold"] > drain, "liveness outlasts the drain"
        ports = {p["name"]: p["containerPort"] for p in container["ports"]}
        assert ports == {"grpc": port, "metrics": int(_arg_value(args, "--metrics-port"))}
        mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
        assert mounts["/catalog"].get("readOnly") and mounts["/models"].get("readOnly")
        assert spec["securityContext"]["runAsNonRoot"] is True
        assert container["securityContext"]["readOnlyRootFilesystem"] is True
        assert container["securityContext"]["allowPrivilegeEscalation"] is False
        assert container["resources"]["requests"] and container["resources"]["limits"]["memory"]
        assert ":" in container["image"] and not container["image"].endswith(":latest")
        gpu = container["resources"]["limits"].get("nvidia.com/gpu")
        if component == "reranker" and name == "prod":
            assert gpu == 1 and container["resources"]["requests"]["nvidia.com/gpu"] == 1
            assert spec["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
            assert any(t["key"] == "nvidia.com/gpu" for t in spec["tolerations"])
        else:
            assert gpu is None and not spec.get("nodeSelector") and not spec.get("tolerations")
    eg_args = by_kind(docs, "Deployment")["roboeye-embed-gate"]["spec"]["template"]["spec"]["containers"][0][
        "args"
    ]
    reranker_target = _arg_value(eg_args, "--reranker")
    service = by_kind(docs, "Service")["roboeye-reranker"]
    assert reranker_target == f"dns:///{service['metadata']['name']}:{service['spec']['ports'][0]['port']}"
    assert service["spec"]["clusterIP"] == "None", "headless, so gRPC sees every re-ranker pod"


def test_services_select_their_pods(rendered):
    _, docs = rendered
    deployments = by_kind(docs, "Deployment")
    for kind in ("Service", "PodDisruptionBudget"):
        for obj in by_kind(docs, kind).values():
            selector = obj["spec"]["selector"]
            selector = selector.get("matchLabels", selector)
            matched = [
                n
                for n, d in deployments.items()
                if selector.items() <= d["spec"]["template"]["metadata"]["labels"].items()
            ]
            assert len(matched) == 1, f"{kind}/{obj['metadata']['name']} selects {matched}"
    for hpa in by_kind(docs, "HorizontalPodAutoscaler").values():
        assert hpa["spec"]["scaleTargetRef"]["name"] in deployments
        assert hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    metrics = by_kind(docs, "HorizontalPodAutoscaler")["roboeye-reranker"]["spec"]["metrics"]
    assert metrics[0]["type"] == "Pods" and metrics[0]["pods"]["metric"]["name"] == "roboeye_queue_depth"
    assert (
        by_kind(docs, "HorizontalPodAutoscaler")["roboeye-embed-gate"]["spec"]["metrics"][0]["resource"][
            "name"
        ]
        == "cpu"
    )


def test_only_embed_gate_reaches_the_reranker(rendered):
    _, docs = rendered
    policy = by_kind(docs, "NetworkPolicy")["roboeye-reranker"]
    rr_labels = by_kind(docs, "Deployment")["roboeye-reranker"]["spec"]["template"]["metadata"]["labels"]
    eg_labels = by_kind(docs, "Deployment")["roboeye-embed-gate"]["spec"]["template"]["metadata"]["labels"]
    assert policy["spec"]["podSelector"]["matchLabels"].items() <= rr_labels.items()
    grpc_rules = [r for r in policy["spec"]["ingress"] if any(p["port"] == 50052 for p in r["ports"])]
    assert len(grpc_rules) == 1
    (peer,) = grpc_rules[0]["from"]
    assert set(peer) == {"podSelector"}, "same namespace, pods only"
    assert peer["podSelector"]["matchLabels"].items() <= eg_labels.items()
    for rule in policy["spec"]["ingress"]:
        if rule is not grpc_rules[0]:
            assert all(p["port"] == 9100 for p in rule["ports"]), "other peers get /metrics only"


def test_reindex_cronjob_publishes_to_the_watched_volume(rendered):
    _, docs = rendered
    (cron,) = by_kind(docs, "CronJob").values()
    assert cron["spec"]["concurrencyPolicy"] == "Forbid"
    spec = cron["spec"]["jobTemplate"]["spec"]["template"]["spec"]
    steps = [c["name"] for c in spec["initContainers"]] + [c["name"] for c in spec["containers"]]
    assert steps == ["clean", "build", "gate", "promote"]
    claims = {
        v["name"]: v["persistentVolumeClaim"]["claimName"]
        for v in spec["volumes"]
        if "persistentVolumeClaim" in v
    }
    assert claims["catalog"] == "roboeye-catalog"
    pvc = by_kind(docs, "PersistentVolumeClaim")["roboeye-catalog"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]
    for deployment in by_kind(docs, "Deployment").values():
        volumes = deployment["spec"]["template"]["spec"]["volumes"]
        assert {
            "name": "catalog",
            "persistentVolumeClaim": {"claimName": "roboeye-catalog", "readOnly": True},
        } in volumes
    scripts = next(v for v in spec["volumes"] if v["name"] == "scripts")["configMap"]["name"]
    assert scripts in by_kind(docs, "ConfigMap"), "generated ConfigMap name (with hash) is referenced"


def test_publish_script_promotes_a_gated_version_atomically(coil_root, tmp_path):
    """The CronJob's promote step on a real bundle: staged version moves into the root, CURRENT follows."""
    from roboeye.bundle import read_manifest, resolve_bundle

    script = DEPLOY / "k8s" / "base" / "reindex" / "publish.py"
    staging, root = tmp_path / "catalog" / ".staging", tmp_path / "catalog"
    shutil.copytree(coil_root, staging)
    staged_version = resolve_bundle(staging).name

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, str(script), *args],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=DEPLOY.parent,
            env={**os.environ, "PYTHONPATH": str(DEPLOY.parent)},
        )

    result = run("promote", f"--staging={staging}", f"--root={root}", "--keep=2")
    assert result.returncode == 0, result.stderr
    assert resolve_bundle(root).name == staged_version
    assert "gate" in read_manifest(resolve_bundle(root)).data
    assert not staging.exists()
    # clean is idempotent; promoting from nothing fails loudly and leaves CURRENT alone
    assert run("clean", f"--staging={staging}").returncode == 0
    failed = run("promote", f"--staging={staging}", f"--root={root}")
    assert failed.returncode != 0 and resolve_bundle(root).name == staged_version


def test_prometheus_adapter_serves_the_metric_the_hpa_asks_for():
    yaml = require_module("yaml")
    values = yaml.safe_load((DEPLOY / "k8s" / "addons" / "prometheus-adapter-values.yaml").read_text())
    (rule,) = values["rules"]["custom"]
    hpa = by_kind(render(DEPLOY / "k8s" / "base"), "HorizontalPodAutoscaler")["roboeye-reranker"]
    metric = hpa["spec"]["metrics"][0]["pods"]["metric"]
    assert rule["name"]["as"] == metric["name"] and rule["seriesQuery"].startswith(metric["name"] + "{")
    relabel = (DEPLOY / "prometheus" / "prometheus-kubernetes.yml").read_text()
    for label in rule["resources"]["overrides"]:
        assert f"target_label: {label}" in relabel, f"scrape config must add the {label} label"
