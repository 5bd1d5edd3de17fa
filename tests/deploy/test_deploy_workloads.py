"""The rendered workloads: every roboeye command parses, probes, drain and resources, selectors, the
reindex CronJob's steps run for real, the metric the HPA asks for."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from deploy_helpers import DEPLOY, require_module
from manifests_helpers import (
    HEALTH_NAMES,
    arg_value,
    by_kind,
    container_env,
    expand,
    pod_specs,
    probe_of,
    render,
    tls_mount,
)

from roboeye_cli.main import build_parser


def test_every_roboeye_command_parses_with_the_cli(rendered):
    """Flags in the manifests, with the ConfigMap values substituted, are ones `roboeye` accepts."""
    _, docs = rendered
    config_maps = by_kind(docs, "ConfigMap")
    parser = build_parser()
    checked = 0
    for _, spec in pod_specs(docs):
        for container in spec.get("initContainers", []) + spec["containers"]:
            args = expand(
                container["command"] + container.get("args", []), container_env(container, config_maps)
            )
            assert args[0] == "roboeye", args
            assert parser.parse_args(args[1:]).func is not None
            checked += 1
    assert checked == 6  # embed-gate, rerank, and the re-index steps: clean, index build, gate train, promote


def test_services_batch_by_their_backend(rendered):
    """Neither service pins a micro-batch size: each takes its backend's default
    (services/common/batching.for_backend, ``gains_from_batches``)."""
    _, docs = rendered
    config_maps = by_kind(docs, "ConfigMap")
    services = 0
    for name, spec in pod_specs(docs):
        for container in spec["containers"]:
            if container["command"][:2] != ["roboeye", "serve"]:
                continue
            args = expand(container["command"] + container["args"], container_env(container, config_maps))
            parsed = build_parser().parse_args(args[1:])
            assert parsed.max_batch is None, f"{name} pins --max-batch={parsed.max_batch}"
            services += 1
    assert services == 2


def test_services_probe_drain_and_resources(rendered):
    name, docs = rendered
    for deployment in by_kind(docs, "Deployment").values():
        component = deployment["metadata"]["labels"]["app.kubernetes.io/component"]
        spec = deployment["spec"]["template"]["spec"]
        (container,) = spec["containers"]
        args = container["args"]
        port = int(arg_value(args, "--port"))
        assert arg_value(args, "--host") == "0.0.0.0"
        assert arg_value(args, "--bundle") == "/catalog"
        assert "--watch-seconds" in " ".join(args)
        tls_server = any(a.startswith("--tls-cert=") for a in args)
        for probe, service in (
            ("readinessProbe", HEALTH_NAMES[component]),
            ("startupProbe", HEALTH_NAMES[component]),
            ("livenessProbe", ""),
        ):
            probe_port, probe_service, tls = probe_of(container, probe)
            assert (probe_port, probe_service) == (port, service), probe
            if not tls_server:
                assert tls is None, f"{probe}: a plaintext port takes the kubelet's own grpc probe"
                continue
            # The kubelet's grpc probe cannot speak TLS: exec the health check with the pod's certificate.
            assert tls is not None, f"{probe} on a TLS port must be an exec probe"
            assert str(tls.tls_ca) == arg_value(args, "--tls-client-ca")
            assert (str(tls.tls_cert), str(tls.tls_key)) == (
                arg_value(args, "--tls-cert"), arg_value(args, "--tls-key"),
            ), "the pod's own certificate (any certificate of the CA may ask health)"  # fmt: skip
            _, certificate = tls_mount(docs, deployment)
            assert tls.tls_name in certificate["spec"]["dnsNames"]
            assert "client auth" in certificate["spec"]["usages"], "the probe presents it as a client"
        drain = float(arg_value(args, "--drain-seconds"))
        grace = float(arg_value(args, "--grace-seconds"))
        pre_stop = container["lifecycle"]["preStop"]["exec"]["command"]
        assert pre_stop[0] == "sleep" and float(pre_stop[1]) == drain, "preStop must match --drain-seconds"
        assert spec["terminationGracePeriodSeconds"] > float(pre_stop[1]) + drain + grace
        liveness = container["livenessProbe"]
        assert liveness["periodSeconds"] * liveness["failureThreshold"] > drain, "liveness outlasts the drain"
        ports = {p["name"]: p["containerPort"] for p in container["ports"]}
        admin = {"admin": int(arg_value(args, "--admin-port"))} if "--admin-port" in " ".join(args) else {}
        assert ports == {"grpc": port, "metrics": int(arg_value(args, "--metrics-port")), **admin}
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
    reranker_target = arg_value(eg_args, "--reranker")
    service = by_kind(docs, "Service")["roboeye-reranker"]
    assert reranker_target == f"dns:///{service['metadata']['name']}:{service['spec']['ports'][0]['port']}"
    assert service["spec"]["clusterIP"] == "None", "headless, so gRPC sees every re-ranker pod"


def test_services_select_their_pods(rendered):
    _, docs = rendered
    deployments = by_kind(docs, "Deployment") | by_kind(docs, "StatefulSet")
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


def _reindex_steps(docs: list[dict], paths: dict[str, str]) -> list[tuple[str, list[str]]]:
    """The CronJob's steps as (name, roboeye arguments), ConfigMap values substituted and the pod's
    paths (``/catalog``, ``/source/...``) replaced by ``paths``."""
    (cron,) = by_kind(docs, "CronJob").values()
    spec = cron["spec"]["jobTemplate"]["spec"]["template"]["spec"]
    config_maps = by_kind(docs, "ConfigMap")
    pod_path = re.compile("|".join(re.escape(p) for p in sorted(paths, key=len, reverse=True)))
    steps = []
    for container in spec["initContainers"] + spec["containers"]:
        args = expand(container["command"] + container.get("args", []), container_env(container, config_maps))
        args = [pod_path.sub(lambda m: paths[m.group()], a) for a in args]
        assert args[0] == "roboeye", args
        steps.append((container["name"], args[1:]))
    return steps


def test_the_reindex_job_publishes_once_with_the_gate(coil_protocol, tmp_path):
    """The CronJob's own steps, run for real on a small catalog: the build and the gate are staged, only
    the calibrated version is ever named by CURRENT, and a promote without a gate changes nothing."""
    from roboeye.bundle import POINTER, STAGED, read_manifest, versions

    catalog, train, _ = coil_protocol
    root = tmp_path / "catalog"
    paths = {
        "/source/catalog.csv": str(catalog),
        "/source/queries_train.csv": str(train),
        "/catalog": str(root),
    }
    steps = dict(_reindex_steps(render(DEPLOY / "k8s" / "base"), paths))
    assert list(steps) == ["clean", "build", "gate", "promote"]

    def run(step: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "roboeye_cli", *steps[step]],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=DEPLOY.parent,
            env={**os.environ, "PYTHONPATH": str(DEPLOY.parent), "OMP_NUM_THREADS": "1"},
        )

    for step in ("clean", "build"):
        result = run(step)
        assert result.returncode == 0, result.stderr
    built = read_manifest(root / STAGED).version
    refused = run("promote")  # the gate step did not run: nothing may be published
    assert refused.returncode != 0 and "has no gate" in refused.stderr and not (root / POINTER).exists()
    for step in ("gate", "promote"):
        result = run(step)
        assert result.returncode == 0, result.stderr
    published = read_manifest(root)  # pinned, every checksum verified
    assert published.content.gate is not None and published.content.gate.parent == built
    assert versions(root) == [published.version] and not (root / STAGED).exists()  # the build's is gone
    assert run("promote").returncode != 0 and read_manifest(root).version == published.version
    assert run("clean").returncode == 0 and versions(root) == [published.version]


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
