"""What both services share around their catalog: their common settings, the Admin service (Reload, and
RecordFeedback where a feedback store is configured), start-up and the serve loop.

Admin never shares the service's port: it gets a listener of its own, on loopback unless it is
served with mutual TLS and an allow-list of client identities.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, dataclass
from pathlib import Path

import grpc
import numpy as np

from roboeye.answers import Verdict
from roboeye.errors import UnsupportedError
from roboeye.feedback import Feedback, FeedbackStore, KnownCatalog, record_feedback
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert, metrics
from services.common.auth import AccessPolicy, AuthorizationInterceptor, describe_caller, is_loopback
from services.common.batching import BatchingConfig
from services.common.bundle_holder import BundleHolder
from services.common.server import RunningServer, start_server
from services.common.tls import ServerTls

log = logging.getLogger(__name__)

ADMIN_SERVICE = pb.DESCRIPTOR.services_by_name["Admin"].full_name


@dataclass(frozen=True)
class AdminConfig:
    """The Admin listener: loopback, or any address with mTLS and an allow-list. ``allow_clients`` may call
    every Admin method; ``feedback_clients`` (exception stations) only RecordFeedback."""

    address: str = "127.0.0.1:0"
    tls: ServerTls | None = None
    allow_clients: tuple[str, ...] = ()  # certificate names (SAN or CN) that may call Admin
    feedback_clients: tuple[str, ...] = ()  # certificate names that may call RecordFeedback only

    def __post_init__(self) -> None:
        mutual = self.tls is not None and self.tls.client_ca is not None
        listed = self.allow_clients or self.feedback_clients
        if listed and not mutual:
            raise ValueError("an Admin allow-list needs mutual TLS (admin cert, key and client CA)")
        if not is_loopback(self.address.rpartition(":")[0]) and not (mutual and listed):
            raise ValueError(
                f"Admin on {self.address} is not loopback: serve it with mutual TLS and an allow-list "
                "of client identities, or bind it to 127.0.0.1"
            )

    def policy(self) -> list[grpc.ServerInterceptor]:
        """The authorisation interceptor of the listener (none on loopback without an allow-list)."""
        if not (self.allow_clients or self.feedback_clients):
            return []
        admin = frozenset(self.allow_clients)
        rules = {
            f"/{ADMIN_SERVICE}/": admin,
            f"/{ADMIN_SERVICE}/RecordFeedback": admin | frozenset(self.feedback_clients),
        }
        return [AuthorizationInterceptor(ADMIN_SERVICE, AccessPolicy(rules))]


@dataclass(frozen=True)
class CatalogServiceConfig:
    """The settings both services take; each service's config adds its own. All but ``bundle`` are
    keyword-only, so a service's own required settings may follow it positionally."""

    bundle: Path  # bundle directory or publish root
    _: KW_ONLY
    address: str = "127.0.0.1:0"
    batching: BatchingConfig = BatchingConfig()  # max_batch None: by the backend (batching.for_backend)
    max_concurrent_rpcs: int = 64
    watch_seconds: float | None = None  # poll the publish pointer this often; None = only Admin.Reload
    tls: ServerTls | None = None
    allow_clients: tuple[str, ...] = ()  # with mTLS: certificate names that may call the service's methods
    admin: AdminConfig | None = None  # the Admin listener; None = no Admin (follow the pointer instead)
    drain_seconds: float = 0.0  # keep serving this long after SIGTERM
    grace_seconds: float = 5.0  # then give in-flight calls this long to finish


@dataclass(frozen=True)
class FeedbackDesk:
    """Where Admin records exception-station feedback: the store, and the served catalog the records are
    checked against (asked once per call: the catalog may have been swapped)."""

    store: FeedbackStore
    catalog: Callable[[], KnownCatalog]


def warm_up_image() -> np.ndarray:
    """The view a service scores once on loading a catalog, so the first call pays no first-use costs:
    (96, 96, 3) uint8 noise, the same each time."""
    return np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8)


def service_policy(
    service_names: Sequence[str], allow_clients: Sequence[str]
) -> list[grpc.ServerInterceptor]:
    """The authorisation interceptor for a service's own methods (none when every client may call)."""
    if not allow_clients:
        return []
    return [
        AuthorizationInterceptor(service_names[0], AccessPolicy.for_services(service_names, allow_clients))
    ]


class AdminServicer(pb_grpc.AdminServicer):
    def __init__(self, holder: BundleHolder, feedback: FeedbackDesk | None = None) -> None:
        self.holder = holder
        self.feedback = feedback
        if feedback is not None:
            # every series exists (at 0) from the first scrape, so the precision's rate() sees the first
            self._outcomes = {
                (verdict, right): metrics.FEEDBACK_RECORDS.labels(verdict.value, outcome)
                for verdict in Verdict
                for right, outcome in ((True, "right"), (False, "wrong"))
            }

    def Reload(self, request: pb.ReloadRequest, context: grpc.ServicerContext) -> pb.ReloadResponse:  # noqa: N802
        previous, current, changed = self.holder.reload(request.bundle, caller=describe_caller(context))
        return pb.ReloadResponse(previous_version=previous, catalog_version=current, changed=changed)

    def RecordFeedback(  # noqa: N802
        self, request: pb.FeedbackRequest, context: grpc.ServicerContext
    ) -> pb.FeedbackResponse:
        if self.feedback is None:
            raise UnsupportedError(
                f"{self.holder.service} records no feedback: serve embed-gate with --feedback-store"
            )
        recorded, receipt = record_feedback(
            self.feedback.store, convert.from_proto_feedback(request), self.feedback.catalog()
        )
        if receipt.created:
            self._observe(recorded)
        log.info("feedback record %d from %s", receipt.record_id, describe_caller(context))
        return convert.to_proto_receipt(receipt)

    def _observe(self, feedback: Feedback) -> None:
        self._outcomes[feedback.answer.verdict, feedback.top_right].inc()


def start_admin(
    holder: BundleHolder, config: AdminConfig, feedback: FeedbackDesk | None = None
) -> RunningServer:
    def register(server: grpc.Server) -> None:
        pb_grpc.add_AdminServicer_to_server(AdminServicer(holder, feedback), server)

    running = start_server(
        config.address,
        register,
        [ADMIN_SERVICE],
        workers=2,
        max_concurrent_rpcs=4,
        tls=config.tls,
        interceptors=config.policy(),
    )
    log.warning(
        "%s: Admin listening on %s", holder.service, f"{config.address.rpartition(':')[0]}:{running.port}"
    )
    return running


def start_catalog_service(
    holder: BundleHolder,
    config: CatalogServiceConfig,
    add_servicer: Callable[[grpc.Server], None],
    service_names: list[str],
    feedback: FeedbackDesk | None = None,
) -> RunningServer:
    """Serve a loaded catalog: the service's own servicer (``allow_clients`` may call it, when given),
    Admin on its own listener if configured (``running.admin_port``; it records ``feedback`` when given),
    then follow the pointer if asked."""
    tls = config.tls
    if config.allow_clients and (tls is None or tls.client_ca is None):
        raise ValueError("a client allow-list needs mutual TLS (--tls-client-ca)")
    running = start_server(
        config.address,
        add_servicer,
        service_names,
        max_concurrent_rpcs=config.max_concurrent_rpcs,
        tls=tls,
        interceptors=service_policy(service_names, config.allow_clients),
    )
    admin_server = start_admin(holder, config.admin, feedback) if config.admin is not None else None
    running.admin_port = admin_server.port if admin_server else None
    if config.watch_seconds:
        holder.watch(config.watch_seconds)

    def stop() -> None:
        if admin_server is not None:
            admin_server.stop(0)
        if feedback is not None:
            feedback.store.close()
        holder.close()

    running.on_stop = stop
    log.info("%s serving catalog %s on port %d", holder.service, holder.version, running.port)
    return running


def serve_until_signalled(
    label: str, running: RunningServer, config: CatalogServiceConfig, metrics_port: int | None
) -> None:
    """``roboeye serve ...``: optional /metrics, the line scripts wait for, then run until SIGTERM."""
    host = config.address.rpartition(":")[0]
    if metrics_port is not None:
        print(f"{label}: metrics on port {metrics.serve_metrics(metrics_port, host)}", flush=True)
    print(f"{label}: serving catalog {config.bundle} on {host}:{running.port}", flush=True)
    running.run_until_signalled(config.grace_seconds, config.drain_seconds)
