"""Helpers of the manifest checks: kustomize rendering, and reading objects, flags, probes, TLS
mounts and environments out of the rendered documents."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from deploy_helpers import require_module, require_tool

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


def arg_value(args: list[str], flag: str) -> str:
    for arg in args:
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    raise AssertionError(f"{flag} missing from {args}")


def arg_values(args: list[str], flag: str) -> list[str]:
    return [a.split("=", 1)[1] for a in args if a.startswith(flag + "=")]


def probe_of(container: dict, name: str) -> tuple[int, str, object | None]:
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


def certificate_names(certificate: dict) -> set[str]:
    """The identities a certificate carries (the allow-lists match DNS/URI SANs and the CN)."""
    spec = certificate["spec"]
    names = {*spec.get("dnsNames", []), *spec.get("uris", [])}
    return names | ({spec["commonName"]} if "commonName" in spec else set())


def tls_mount(docs: list[dict], deployment: dict) -> tuple[str, dict]:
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


def secret_file(mount: str, path: str) -> str:
    """The Secret key a flag's file path names, asserting it lies in the certificate mount."""
    folder, _, key = path.rpartition("/")
    assert folder == mount and key in SECRET_KEYS, f"{path} is not one of {sorted(SECRET_KEYS)} in {mount}"
    return key


def expand(args: list[str], env: dict[str, str]) -> list[str]:
    def one(arg: str) -> str:
        def sub(match: re.Match) -> str:
            assert match.group(1) in env, f"$({match.group(1)}) is not defined by the ConfigMap or env"
            return env[match.group(1)]

        return re.sub(r"\$\((\w+)\)", sub, arg)

    return [one(a) for a in args]


def container_env(container: dict, config_maps: dict[str, dict]) -> dict[str, str]:
    env = {}
    for source in container.get("envFrom", []):
        env.update(config_maps[source["configMapRef"]["name"]]["data"])
    env.update({e["name"]: e.get("value", "1") for e in container.get("env", [])})
    return env
