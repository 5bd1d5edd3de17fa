"""Server plumbing both services share: interceptors, health, reflection, message limits, shutdown."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from services.common.metrics import MetricsInterceptor
from services.common.status import DomainErrorInterceptor
from services.common.tls import ServerTls

log = logging.getLogger(__name__)

# 3 views of at most 8 MiB each, plus headroom; Rerank carries the same views.
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
MESSAGE_OPTIONS: list[tuple[str, object]] = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
]


def client_options(service: str, attempts: int = 3) -> list[tuple[str, object]]:
    """Channel options for calling ``service``: message limits and a bounded retry of UNAVAILABLE.

    gRPC keeps retries within the call's deadline.
    """
    retry = {
        "loadBalancingConfig": [{"round_robin": {}}],  # spread over every resolved peer, not the first
        "methodConfig": [
            {
                "name": [{"service": service}],
                "retryPolicy": {
                    "maxAttempts": attempts,
                    "initialBackoff": "0.02s",
                    "maxBackoff": "0.2s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        ],
    }
    return [
        *MESSAGE_OPTIONS,
        ("grpc.enable_retries", 1),
        ("grpc.service_config", json.dumps(retry)),
        # Reconnect to a restarted peer within a second, not gRPC's default of up to two minutes.
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
    ]


@dataclass
class RunningServer:
    """A started gRPC server with its bound port and health servicer."""

    server: grpc.Server
    port: int
    health: health.HealthServicer
    service_names: list[str]

    def set_serving(self, serving: bool) -> None:
        status = (
            health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in [*self.service_names, ""]:
            self.health.set(name, status)

    on_stop: Callable[[], None] = lambda: None
    admin_port: int | None = None  # the Admin listener's port, when the service has one

    def stop(self, grace: float = 5.0, drain: float = 0.0) -> None:
        """Drain: report NOT_SERVING and keep serving ``drain`` seconds (load balancers move away), then
        refuse new calls (UNAVAILABLE) and let in-flight calls finish within ``grace`` seconds."""
        self.set_serving(False)
        if drain > 0:
            time.sleep(drain)
        self.server.stop(grace).wait()
        self.on_stop()

    def run_until_signalled(self, grace: float = 5.0, drain: float = 0.0) -> None:
        """Block until SIGTERM or SIGINT, then drain and stop."""
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        stop.wait()
        log.info("stopping: NOT_SERVING, %.1f s drain, then %.1f s grace for in-flight calls", drain, grace)
        self.stop(grace, drain)


def start_server(
    address: str,
    register: Callable[[grpc.Server], None],
    service_names: Sequence[str],
    workers: int = 16,
    max_concurrent_rpcs: int | None = None,
    tls: ServerTls | None = None,
    interceptors: Sequence[grpc.ServerInterceptor] = (),
) -> RunningServer:
    """Start a server with our interceptors, health and reflection, and report SERVING.

    Callers load and warm their catalog before calling this, so SERVING means
    ready. ``address`` may end in ':0' to bind a free port. Past
    ``max_concurrent_rpcs`` calls in flight, gRPC answers RESOURCE_EXHAUSTED.
    ``interceptors`` (authorisation) run after the metrics and before the error mapping.
    """
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers),
        interceptors=[MetricsInterceptor(), *interceptors, DomainErrorInterceptor()],
        options=MESSAGE_OPTIONS,
        maximum_concurrent_rpcs=max_concurrent_rpcs,
    )
    register(server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        [*service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], server
    )
    port = server.add_secure_port(address, tls.credentials()) if tls else server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"could not bind {address}")
    running = RunningServer(server, port, health_servicer, list(service_names))
    server.start()
    running.set_serving(True)
    return running
