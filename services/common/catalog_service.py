"""What both services share around their catalog: the Admin service (Reload), start-up and the serve loop."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc

from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import metrics
from services.common.catalog_holder import CatalogHolder
from services.common.server import RunningServer, start_server
from services.common.tls import ServerTls

log = logging.getLogger(__name__)

ADMIN_SERVICE = pb.DESCRIPTOR.services_by_name["Admin"].full_name


class AdminServicer(pb_grpc.AdminServicer):
    def __init__(self, holder: CatalogHolder) -> None:
        self.holder = holder

    def Reload(self, request: pb.ReloadRequest, context: grpc.ServicerContext) -> pb.ReloadResponse:  # noqa: N802
        previous, current, changed = self.holder.reload(Path(request.bundle) if request.bundle else None)
        return pb.ReloadResponse(previous_version=previous, catalog_version=current, changed=changed)


def start_catalog_service(
    holder: CatalogHolder,
    address: str,
    add_servicer: Callable[[grpc.Server], None],
    service_names: list[str],
    *,
    max_concurrent_rpcs: int,
    tls: ServerTls | None,
    watch_seconds: float | None,
) -> RunningServer:
    """Serve a loaded catalog: the service's own servicer plus Admin, then follow the pointer if asked."""

    def register(server: grpc.Server) -> None:
        add_servicer(server)
        pb_grpc.add_AdminServicer_to_server(AdminServicer(holder), server)

    running = start_server(address, register, service_names, max_concurrent_rpcs=max_concurrent_rpcs, tls=tls)
    if watch_seconds:
        holder.watch(watch_seconds)
    running.on_stop = holder.close
    log.info("%s serving catalog %s on port %d", holder.service, holder.version, running.port)
    return running


def serve_until_signalled(label: str, running: RunningServer, config: Any, metrics_port: int | None) -> None:
    """``roboeye serve ...``: optional /metrics, the line scripts wait for, then run until SIGTERM.

    ``config`` is either service's config (bundle, address, grace_seconds, drain_seconds).
    """
    host = config.address.rpartition(":")[0]
    if metrics_port is not None:
        print(f"{label}: metrics on port {metrics.serve_metrics(metrics_port, host)}", flush=True)
    print(f"{label}: serving catalog {config.bundle} on {host}:{running.port}", flush=True)
    running.run_until_signalled(config.grace_seconds, config.drain_seconds)
