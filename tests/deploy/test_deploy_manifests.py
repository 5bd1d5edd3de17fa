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

from roboeye_cli.main import build_parser
from services.common.auth import is_loopback
from services.common.healthcheck import build_parser as healthcheck_parser

OVERLAYS = ["dev", "prod"]
K8S_VERSION = "1.30.0"
HEALTH_NAMES = {"embed-gate": "roboeye.v1.Identifier", "reranker": "roboeye.v1.Reranker"}
CERT_MANAGER = "cert-manager.io/v1"  # CRDs: not in the Kubernetes schemas, checked by the tests below
SECRET_KEYS = {"tls.crt", "tls.key", "ca.crt"}  # what cert-manager writes into a Certificate's Secret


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
        if doc["apiVersion"] == CERT_MANAGER:
            assert doc["kind"] in ("Issuer", "Certificate"), doc["kind"]
            continue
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


def _arg_values(args: list[str], flag: str) -> list[str]:
    return [a.split("=", 1)[1] for a in args if a.startswith(flag + "=")]


def _probe(container: dict, name: str) -> tuple[int, str, object | None]:
    """(port, health service name, parsed exec probe or None for a native grpc probe)."""
    probe = container[name]
    if "grpc" in probe:
        return probe["grpc"]["port"], probe["grpc"]["service"], None
    command = probe["exec"]["command"]
    assert command[:3] == ["python", "-m", "services.common.healthcheck"], command
    parsed = healthcheck_parser().parse_args(command[3:])
    assert is_loopback(parsed.host), "an exec probe asks its own pod"
    assert probe["timeoutSeconds"] > parsed.timeout, f"{name}: the kubelet must outwait the probe"
    return parsed.port, parsed.service, parsed


def _certificate_names(certificate: dict) -> set[str]:
    """The identities a certificate carries (the allow-lists match DNS/URI SANs and the CN)."""
    spec = certificate["spec"]
    names = {*spec.get("dnsNames", []), *spec.get("uris", [])}
    return names | ({spec["commonName"]} if "commonName" in spec else set())


def _tls_mount(docs: list[dict], deployment: dict) -> tuple[str, dict]:
    """(mount path, Certificate) of the one certificate Secret a Deployment mounts."""
    spec = deployment["spec"]["template"]["spec"]
    certificates = {c["spec"]["secretName"]: c for c in by_kind(docs, "Certificate").values()}
    secrets = [v for v in spec["volumes"] if "secret" in v]
    assert len(secrets) == 1, f"{deployment['metadata']['name']} mounts {secrets}"
    (volume,) = secrets
    assert volume["secret"]["secretName"] in certificates, "the Secret is a cert-manager Certificate's"
    assert volume["secret"].get("defaultMode", 0o644) & 0o007 == 0, "keys are not world-readable"
    (container,) = spec["containers"]
    (mount,) = [m for m in container["volumeMounts"] if m["name"] == volume["name"]]
    assert mount.get("readOnly") is True
    return mount["mountPath"].rstrip("/"), certificates[volume["secret"]["secretName"]]


def _secret_file(mount: str, path: str) -> str:
    """The Secret key a flag's file path names, asserting it lies in the certificate mount."""
    folder, _, key = path.rpartition("/")
    assert folder == mount and key in SECRET_KEYS, f"{path} is not one of {sorted(SECRET_KEYS)} in {mount}"
    return key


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


def test_services_batch_by_their_backend(rendered):
    """Neither service pins a micro-batch size: each takes its backend's default
    (services/common/batching.for_backend), so the CPU backends the re-index job builds serve unbatched."""
    _, docs = rendered
    config_maps = by_kind(docs, "ConfigMap")
    services = 0
    for name, spec in pod_specs(docs):
        for container in spec["containers"]:
            if container["command"][:2] != ["roboeye", "serve"]:
                continue
            args = _expand(container["command"] + container["args"], _container_env(container, config_maps))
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
        port = int(_arg_value(args, "--port"))
        assert _arg_value(args, "--host") == "0.0.0.0"
        assert _arg_value(args, "--bundle") == "/catalog"
        assert "--watch-seconds" in " ".join(args)
        tls_server = any(a.startswith("--tls-cert=") for a in args)
        for probe, service in (
            ("readinessProbe", HEALTH_NAMES[component]),
            ("startupProbe", HEALTH_NAMES[component]),
            ("livenessProbe", ""),
        ):
            probe_port, probe_service, tls = _probe(container, probe)
            assert (probe_port, probe_service) == (port, service), probe
            if not tls_server:
                assert tls is None, f"{probe}: a plaintext port takes the kubelet's own grpc probe"
                continue
            # The kubelet's grpc probe cannot speak TLS: exec the health check with the pod's certificate.
            assert tls is not None, f"{probe} on a TLS port must be an exec probe"
            assert str(tls.tls_ca) == _arg_value(args, "--tls-client-ca")
            assert (str(tls.tls_cert), str(tls.tls_key)) == (
                _arg_value(args, "--tls-cert"), _arg_value(args, "--tls-key"),
            ), "the pod's own certificate (any certificate of the CA may ask health)"  # fmt: skip
            _, certificate = _tls_mount(docs, deployment)
            assert tls.tls_name in certificate["spec"]["dnsNames"]
            assert "client auth" in certificate["spec"]["usages"], "the probe presents it as a client"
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


def test_certificates_come_from_a_private_ca_and_are_mounted(rendered):
    """cert-manager: a self-signed Issuer makes the CA, a CA Issuer signs one Certificate per service,
    each Deployment mounts its own Secret read-only and restarts (Reloader) when it is renewed."""
    _, docs = rendered
    issuers, certificates = by_kind(docs, "Issuer"), by_kind(docs, "Certificate")
    assert all(d["apiVersion"] == CERT_MANAGER for d in [*issuers.values(), *certificates.values()])
    (ca,) = [c for c in certificates.values() if c["spec"].get("isCA")]
    assert issuers[ca["spec"]["issuerRef"]["name"]]["spec"] == {"selfSigned": {}}
    (ca_issuer,) = [i for i in issuers.values() if i["spec"].get("ca")]
    assert ca_issuer["spec"]["ca"]["secretName"] == ca["spec"]["secretName"]
    leaves = {n: c for n, c in certificates.items() if c is not ca}
    for name, certificate in leaves.items():
        spec = certificate["spec"]
        issuer = {"group": "cert-manager.io", "kind": "Issuer", "name": ca_issuer["metadata"]["name"]}
        assert spec["issuerRef"] == issuer, f"{name} is signed by the private CA"
        hours = {k: float(spec[k].rstrip("h")) for k in ("duration", "renewBefore")}
        assert 0 < hours["renewBefore"] < hours["duration"], name
        assert spec["privateKey"]["rotationPolicy"] == "Always", f"{name}: a new key on every renewal"
        assert "client auth" in spec["usages"]
    deployments = by_kind(docs, "Deployment")
    mounted = {}
    for deployment in deployments.values():
        _, certificate = _tls_mount(docs, deployment)
        mounted[deployment["metadata"]["name"]] = certificate["metadata"]["name"]
        annotations = deployment["metadata"].get("annotations", {})
        assert annotations.get("secret.reloader.stakater.com/reload") == certificate["spec"]["secretName"]
    assert sorted(mounted.values()) == sorted(leaves), "one Certificate per service, each mounted once"
    assert "server auth" in certificates[mounted["roboeye-reranker"]]["spec"]["usages"]


def test_reranker_serves_embed_gate_only_over_mutual_tls(rendered):
    _, docs = rendered
    deployments, certificates = by_kind(docs, "Deployment"), by_kind(docs, "Certificate")
    rr, eg = deployments["roboeye-reranker"], deployments["roboeye-embed-gate"]
    rr_args, eg_args = (d["spec"]["template"]["spec"]["containers"][0]["args"] for d in (rr, eg))
    rr_mount, rr_certificate = _tls_mount(docs, rr)
    eg_mount, eg_certificate = _tls_mount(docs, eg)
    # the re-ranker: TLS with its own certificate, client certificates of the CA required, Rerank allow-list
    assert _secret_file(rr_mount, _arg_value(rr_args, "--tls-cert")) == "tls.crt"
    assert _secret_file(rr_mount, _arg_value(rr_args, "--tls-key")) == "tls.key"
    assert _secret_file(rr_mount, _arg_value(rr_args, "--tls-client-ca")) == "ca.crt"
    allowed = _arg_values(rr_args, "--allow-client")
    assert allowed and set(allowed) <= _certificate_names(eg_certificate), "embed-gate's identity only"
    others = [c for c in certificates.values() if c is not eg_certificate]
    assert not any(set(allowed) & _certificate_names(c) for c in others), "no other certificate calls Rerank"
    # embed-gate: the CA, its client certificate and the re-ranker's name
    assert _secret_file(eg_mount, _arg_value(eg_args, "--reranker-ca")) == "ca.crt"
    assert _secret_file(eg_mount, _arg_value(eg_args, "--reranker-cert")) == "tls.crt"
    assert _secret_file(eg_mount, _arg_value(eg_args, "--reranker-key")) == "tls.key"
    host = _arg_value(eg_args, "--reranker").removeprefix("dns:///").rpartition(":")[0]
    assert _arg_value(eg_args, "--reranker-name") == host
    assert host in rr_certificate["spec"]["dnsNames"], "the name embed-gate checks is in the certificate"
    assert rr_certificate["spec"]["issuerRef"] == eg_certificate["spec"]["issuerRef"], "one CA for both ends"
    # parsed by the real CLI: mutual TLS on both ends
    config_maps = by_kind(docs, "ConfigMap")
    rr_container, eg_container = (d["spec"]["template"]["spec"]["containers"][0] for d in (rr, eg))
    rr_parsed = build_parser().parse_args(
        ["serve", "rerank", *_expand(rr_args, _container_env(rr_container, config_maps))]
    )
    assert rr_parsed.tls_client_ca is not None and rr_parsed.allow_client == allowed
    eg_parsed = build_parser().parse_args(
        ["serve", "embed-gate", *_expand(eg_args, _container_env(eg_container, config_maps))]
    )
    assert eg_parsed.reranker_cert is not None and eg_parsed.reranker_key is not None


def test_admin_is_reachable_from_no_manifest(rendered):
    """Catalogs reach the services through /catalog/CURRENT (the re-index job's promote step and
    --watch-seconds): no container starts an Admin listener and no port beyond gRPC and metrics is open."""
    _, docs = rendered
    for name, spec in pod_specs(docs):
        for container in spec.get("initContainers", []) + spec["containers"]:
            admin = [a for a in container.get("args", []) + container["command"] if a.startswith("--admin")]
            assert not admin, f"{name}/{container['name']} starts Admin: {admin}"
            if container["command"][:2] == ["roboeye", "serve"]:
                assert "--watch-seconds" in " ".join(container["args"]), "follows CURRENT instead"
    served = {50051, 50052, 9100}
    for deployment in by_kind(docs, "Deployment").values():
        (container,) = deployment["spec"]["template"]["spec"]["containers"]
        assert {p["containerPort"] for p in container["ports"]} <= served
    for service in by_kind(docs, "Service").values():
        assert {p["port"] for p in service["spec"]["ports"]} <= served
    for policy in by_kind(docs, "NetworkPolicy").values():
        for rule in policy["spec"].get("ingress", []):
            assert {p["port"] for p in rule["ports"]} <= served, policy["metadata"]["name"]


def test_network_policies_admit_named_peers_only(rendered):
    """Every pod is behind an ingress policy; every rule names its peers and its ports."""
    _, docs = rendered
    policies = list(by_kind(docs, "NetworkPolicy").values())
    for name, _ in pod_specs(docs):
        labels = next(
            d["spec"]["template"]["metadata"]["labels"] if d["kind"] == "Deployment"
            else d["spec"]["jobTemplate"]["spec"]["template"]["metadata"]["labels"]
            for d in docs if d["kind"] in ("Deployment", "CronJob") and d["metadata"]["name"] == name
        )  # fmt: skip
        selecting = [p for p in policies if p["spec"]["podSelector"]["matchLabels"].items() <= labels.items()]
        assert selecting and all("Ingress" in p["spec"]["policyTypes"] for p in selecting), name
    for policy in policies:
        for rule in policy["spec"]["ingress"]:
            assert rule.get("from") and rule.get("ports"), f"{policy['metadata']['name']}: open rule {rule}"
            for peer in rule["from"]:
                assert "ipBlock" not in peer and any(s.get("matchLabels") for s in peer.values()), peer
    eg = by_kind(docs, "NetworkPolicy")["roboeye-embed-gate"]
    (identify,) = [r for r in eg["spec"]["ingress"] if any(p["port"] == 50051 for p in r["ports"])]
    labelled = {"namespaceSelector": {"matchLabels": {"roboeye.io/identify-client": "true"}}}
    assert identify["from"] == [labelled]
    assert by_kind(docs, "NetworkPolicy")["roboeye-reindex"]["spec"]["ingress"] == []
