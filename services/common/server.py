"""Server plumbing both services share: interceptors, health, reflection, message limits, shutdown."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from services.common.status import DomainErrorInterceptor

log = logging.getLogger(__name__)

# 3 views of at most 8 MiB each, plus headroom; Rerank carries the same views.
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
MESSAGE_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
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

    def stop(self, grace: float = 5.0) -> None:
        """Report NOT_SERVING, refuse new calls, let in-flight calls finish within ``grace`` seconds."""
        self.set_serving(False)
        self.server.stop(grace).wait()

    def run_until_signalled(self, grace: float = 5.0) -> None:
        """Block until SIGTERM or SIGINT, then stop gracefully."""
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        stop.wait()
        log.info("stopping: health NOT_SERVING, %.1f s grace for in-flight calls", grace)
        self.stop(grace)


def start_server(
    address: str,
    register: Callable[[grpc.Server], None],
    service_names: Sequence[str],
    workers: int = 8,
) -> RunningServer:
    """Start a server with our interceptor, health and reflection, and report SERVING.

    Callers load their catalog before calling this, so SERVING means ready.
    ``address`` may end in ':0' to bind a free port.
    """
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers),
        interceptors=[DomainErrorInterceptor()],
        options=MESSAGE_OPTIONS,
    )
    register(server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        [*service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], server
    )
    port = server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"could not bind {address}")
    running = RunningServer(server, port, health_servicer, list(service_names))
    server.start()
    running.set_serving(True)
    return running
