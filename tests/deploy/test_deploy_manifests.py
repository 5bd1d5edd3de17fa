"""Kubernetes manifests rendered by the real kustomize (kubectl kustomize), validated against the
Kubernetes schemas offline (kubernetes-validate)."""

from __future__ import annotations

from deploy_helpers import DEPLOY, require_module
from manifests_helpers import CERT_MANAGER, K8S_VERSION, by_kind, render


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
