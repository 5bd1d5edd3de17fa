"""The rendered security: certificates from a private CA, mutual TLS to the re-ranker, no manifest
reaching Admin but exception stations' RecordFeedback, NetworkPolicies admitting named peers only."""

from __future__ import annotations

from manifests_helpers import (
    CERT_MANAGER,
    arg_value,
    arg_values,
    by_kind,
    certificate_names,
    container_env,
    expand,
    pod_specs,
    secret_file,
    tls_mount,
)

from roboeye_cli.main import build_parser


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
        _, certificate = tls_mount(docs, deployment)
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
    rr_mount, rr_certificate = tls_mount(docs, rr)
    eg_mount, eg_certificate = tls_mount(docs, eg)
    # the re-ranker: TLS with its own certificate, client certificates of the CA required, Rerank allow-list
    assert secret_file(rr_mount, arg_value(rr_args, "--tls-cert")) == "tls.crt"
    assert secret_file(rr_mount, arg_value(rr_args, "--tls-key")) == "tls.key"
    assert secret_file(rr_mount, arg_value(rr_args, "--tls-client-ca")) == "ca.crt"
    allowed = arg_values(rr_args, "--allow-client")
    assert allowed and set(allowed) <= certificate_names(eg_certificate), "embed-gate's identity only"
    others = [c for c in certificates.values() if c is not eg_certificate]
    assert not any(set(allowed) & certificate_names(c) for c in others), "no other certificate calls Rerank"
    # embed-gate: the CA, its client certificate and the re-ranker's name
    assert secret_file(eg_mount, arg_value(eg_args, "--reranker-ca")) == "ca.crt"
    assert secret_file(eg_mount, arg_value(eg_args, "--reranker-cert")) == "tls.crt"
    assert secret_file(eg_mount, arg_value(eg_args, "--reranker-key")) == "tls.key"
    host = arg_value(eg_args, "--reranker").removeprefix("dns:///").rpartition(":")[0]
    assert arg_value(eg_args, "--reranker-name") == host
    assert host in rr_certificate["spec"]["dnsNames"], "the name embed-gate checks is in the certificate"
    assert rr_certificate["spec"]["issuerRef"] == eg_certificate["spec"]["issuerRef"], "one CA for both ends"
    # parsed by the real CLI: mutual TLS on both ends
    config_maps = by_kind(docs, "ConfigMap")
    rr_container, eg_container = (d["spec"]["template"]["spec"]["containers"][0] for d in (rr, eg))
    rr_parsed = build_parser().parse_args(
        ["serve", "rerank", *expand(rr_args, container_env(rr_container, config_maps))]
    )
    assert rr_parsed.tls_client_ca is not None and rr_parsed.allow_client == allowed
    eg_parsed = build_parser().parse_args(
        ["serve", "embed-gate", *expand(eg_args, container_env(eg_container, config_maps))]
    )
    assert eg_parsed.reranker_cert is not None and eg_parsed.reranker_key is not None


def test_admin_serves_exception_stations_only(rendered):
    """Catalogs reach the services through /catalog/CURRENT (the re-index job's promote step and
    --watch-seconds), so no one may Reload: only embed-gate serves Admin, over mutual TLS with its own
    certificate, and only for exception stations' RecordFeedback (--feedback-allow, no --admin-allow),
    from namespaces labelled roboeye.io/exception-station. The feedback DSN comes from a Secret."""
    _, docs = rendered
    config_maps = by_kind(docs, "ConfigMap")
    for name, spec in pod_specs(docs):
        for container in spec.get("initContainers", []) + spec["containers"]:
            admin = [a for a in container.get("args", []) + container["command"] if a.startswith("--admin")]
            assert not admin or name == "roboeye-embed-gate", (
                f"{name}/{container['name']} starts Admin: {admin}"
            )
            if container["command"][:2] == ["roboeye", "serve"]:
                assert "--watch-seconds" in " ".join(container["args"]), "follows CURRENT instead"
    eg = by_kind(docs, "Deployment")["roboeye-embed-gate"]
    (container,) = eg["spec"]["template"]["spec"]["containers"]
    mount, certificate = tls_mount(docs, eg)
    args = expand(container["command"] + container["args"], container_env(container, config_maps))
    parsed = build_parser().parse_args(args[1:])
    assert parsed.admin_port == 50053 and parsed.admin_allow is None
    assert parsed.feedback_allow == ["roboeye-exception-station"]
    files = (parsed.admin_tls_cert, parsed.admin_tls_key, parsed.admin_client_ca)
    assert [secret_file(mount, str(f)) for f in files] == ["tls.crt", "tls.key", "ca.crt"]
    assert "server auth" in certificate["spec"]["usages"]
    (dsn,) = [e for e in container["env"] if e["name"] == "ROBOEYE_FEEDBACK_STORE"]
    assert dsn["valueFrom"] == {"secretKeyRef": {"name": "roboeye-feedback-db", "key": "dsn"}}
    served = {50051, 50052, 50053, 9100}
    for deployment in by_kind(docs, "Deployment").values():
        (container,) = deployment["spec"]["template"]["spec"]["containers"]
        ports = {p["containerPort"] for p in container["ports"]}
        assert ports <= served and (50053 not in ports or deployment is eg)
    for service in by_kind(docs, "Service").values():
        assert {p["port"] for p in service["spec"]["ports"]} <= served | {5432}
    stations = [{"namespaceSelector": {"matchLabels": {"roboeye.io/exception-station": "true"}}}]
    for policy in by_kind(docs, "NetworkPolicy").values():
        for rule in policy["spec"].get("ingress", []):
            ports = {p["port"] for p in rule["ports"]}
            assert ports <= served | {5432}, policy["metadata"]["name"]
            assert 50053 not in ports or rule["from"] == stations, rule
    eg_policy = by_kind(docs, "NetworkPolicy")["roboeye-embed-gate"]
    assert any(50053 in {p["port"] for p in r["ports"]} for r in eg_policy["spec"]["ingress"])


def test_only_embed_gate_reaches_the_feedback_database(rendered):
    _, docs = rendered
    (database,) = by_kind(docs, "StatefulSet").values()
    spec = database["spec"]["template"]["spec"]
    assert spec["securityContext"]["runAsNonRoot"] and not spec["automountServiceAccountToken"]
    (container,) = spec["containers"]
    assert container["securityContext"]["readOnlyRootFilesystem"]
    (password,) = [e for e in container["env"] if e["name"] == "POSTGRES_PASSWORD"]
    assert password["valueFrom"]["secretKeyRef"]["name"] == "roboeye-feedback-db"
    labels = database["spec"]["template"]["metadata"]["labels"]
    (policy,) = [
        p for p in by_kind(docs, "NetworkPolicy").values()
        if p["spec"]["podSelector"]["matchLabels"].items() <= labels.items()
    ]  # fmt: skip
    eg_name = {"podSelector": {"matchLabels": {"app.kubernetes.io/name": "roboeye-embed-gate"}}}
    assert policy["spec"]["ingress"] == [{"from": [eg_name], "ports": [{"port": 5432, "protocol": "TCP"}]}]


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
