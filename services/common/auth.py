"""Who is calling and whether they may: client identities from mutual TLS, a per-method allow-list.

Identities are the DNS/URI subject alternative names and the common name of the client certificate
gRPC verified against the client CA. Methods no rule names (health, reflection) stay open to any
client the transport admits, so probes need no special certificate.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import grpc

from services.common.metrics import REJECTED

log = logging.getLogger(__name__)

_IDENTITY_KEYS = ("x509_subject_alternative_name", "x509_common_name")


def caller_identities(context: grpc.ServicerContext) -> list[str]:
    """The verified certificate names of the caller; empty without a client certificate."""
    auth = context.auth_context() or {}
    names: list[str] = []
    for key in _IDENTITY_KEYS:
        for value in auth.get(key, []):
            name = value.decode(errors="replace")
            if name not in names:
                names.append(name)
    return names


def describe_caller(context: grpc.ServicerContext) -> str:
    """For logs: the peer address and its certificate names."""
    names = caller_identities(context)
    return f"{context.peer()} ({', '.join(names) if names else 'no client certificate'})"


def is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class AccessPolicy:
    """``rules`` maps '/pkg.Service/' (every method) or '/pkg.Service/Method' to the identities allowed."""

    rules: Mapping[str, frozenset[str]] = field(default_factory=dict)

    @classmethod
    def for_services(cls, services: Iterable[str], identities: Iterable[str]) -> AccessPolicy:
        allowed = frozenset(identities)
        return cls({f"/{service}/": allowed for service in services})

    def rule_for(self, method: str) -> frozenset[str] | None:
        if method in self.rules:
            return self.rules[method]
        return self.rules.get(method[: method.rfind("/") + 1])

    def allows(self, method: str, identities: Iterable[str]) -> bool:
        rule = self.rule_for(method)
        return rule is None or not rule.isdisjoint(identities)


class AuthorizationInterceptor(grpc.ServerInterceptor):
    """PERMISSION_DENIED for a call whose client identity its method's rule does not list."""

    def __init__(self, service: str, policy: AccessPolicy) -> None:
        self.service, self.policy = service, policy

    def intercept_service(self, continuation: Callable, handler_call_details: grpc.HandlerCallDetails) -> Any:
        handler = continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None or handler.unary_unary is None or self.policy.rule_for(method) is None:
            return handler
        behaviour = handler.unary_unary

        def checked(request: Any, context: grpc.ServicerContext) -> Any:
            if not self.policy.allows(method, caller_identities(context)):
                REJECTED.labels(self.service, "permission_denied").inc()
                log.warning("%s denied to %s", method, describe_caller(context))
                context.abort(grpc.StatusCode.PERMISSION_DENIED, f"{method} is not allowed for this client")
            return behaviour(request, context)

        return grpc.unary_unary_rpc_method_handler(
            checked,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )
