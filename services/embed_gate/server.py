"""``roboeye serve embed-gate``: the Identifier servicer and its server."""

from __future__ import annotations

import logging
import threading
from collections.abc import Container
from dataclasses import dataclass
from pathlib import Path

import grpc

from roboeye.answers import Ambiguity, Identification, IdentifyRequest, RerankPolicy, Verdict
from roboeye.bundle import MANIFEST
from roboeye.feedback import open_store
from roboeye.identify import IdentifyCatalog, IdentifyEngine, IdentifySettings
from roboeye.images import encode_image
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert, metrics
from services.common.batching import MicroBatcher, for_backend
from services.common.bundle_holder import BundleHolder, ServedEngine, publish_catalog_metrics
from services.common.catalog_service import (
    CatalogServiceConfig,
    FeedbackDesk,
    serve_until_signalled,
    start_catalog_service,
    warm_up_image,
)
from services.common.server import RunningServer
from services.common.tls import ChannelTls
from services.embed_gate.remote_reranker import GrpcReranker

log = logging.getLogger(__name__)
SERVICE = "embed_gate"
SERVICE_NAMES = [pb.DESCRIPTOR.services_by_name["Identifier"].full_name]
STAGES = ("decode", "embed", "search", "gate", "rerank", "total")


@dataclass(frozen=True)
class EmbedGateConfig(CatalogServiceConfig):
    """``roboeye serve embed-gate``: the settings both services take, and the re-ranker to call."""

    reranker: str  # HOST:PORT of the re-ranking service
    default_deadline_seconds: float = 2.0  # for calls that bring none
    rerank_margin_seconds: float = 0.05  # kept back from the time left when calling the re-ranker
    settings: IdentifySettings = IdentifySettings()
    reranker_tls: ChannelTls | None = None
    feedback_store: str | None = None  # DSN (sqlite:///PATH, postgresql://...): Admin records feedback

    def __post_init__(self) -> None:
        if self.feedback_store and self.admin is None:
            raise ValueError("a feedback store needs the Admin listener (--admin-port), where it is recorded")


ServedIdentify = ServedEngine[IdentifyEngine]


def _load(bundle: Path, config: EmbedGateConfig, reranker: GrpcReranker) -> ServedIdentify:
    engine = IdentifyEngine(IdentifyCatalog.load(bundle), reranker, config.settings)
    # before the batcher's thread starts: a refused catalog leaves no thread holding it
    engine.identify(IdentifyRequest(views=[encode_image(warm_up_image())], policy=RerankPolicy.NEVER))
    embedder = engine.catalog.embedder
    batching = for_backend(config.batching, embedder.gains_from_batches)
    batcher = MicroBatcher(SERVICE, "embed", embedder.embed_queries_and_features, batching)
    return ServedIdentify(engine, batcher)


# Made once: every stage's series exists (at 0) from the first scrape, so rate() sees the first
# requests, and no call pays for the label lookup.
_STAGE_SECONDS = {stage: metrics.STAGE_SECONDS.labels(SERVICE, stage) for stage in STAGES}
# Every verdict's series too: a share of IDENTIFIED answers (the drift alert's) is 0 from the start,
# not missing until the first one.
_VERDICTS = {verdict: metrics.VERDICTS.labels(verdict.value) for verdict in Verdict}
_AMBIGUITIES = {
    why: metrics.AMBIGUOUS.labels(why.value) for why in Ambiguity if why is not Ambiguity.UNSPECIFIED
}


def _observe(answer: Identification, policy: RerankPolicy) -> None:
    for stage, histogram in _STAGE_SECONDS.items():
        histogram.observe(getattr(answer.timings, f"{stage}_seconds"))
    fired = answer.reranked or answer.degraded
    metrics.GATE_DECISIONS.labels(policy.value, "rerank" if fired else "keep_2d").inc()
    if answer.degraded_reason:
        metrics.DEGRADED.labels(answer.degraded_reason).inc()
    _VERDICTS[answer.verdict].inc()
    if answer.ambiguity in _AMBIGUITIES:
        _AMBIGUITIES[answer.ambiguity].inc()
    if answer.scores_2d:
        metrics.TOP_SCORE_2D.observe(answer.scores_2d[0])
    if answer.confidence is not None:
        metrics.CONFIDENCE.observe(answer.confidence)
    if answer.references_verified:
        metrics.RERANK_REFERENCES.observe(answer.references_verified)


@dataclass(frozen=True)
class ServedCatalogFacts:
    """The served catalog as feedback is checked against it (``roboeye.feedback.KnownCatalog``)."""

    served_version: str
    root: Path  # the publish root: an answer may come from a version served before this one
    items: Container[str]

    def has_version(self, version: str) -> bool:
        return version == self.served_version or (self.root / version / MANIFEST).is_file()

    def has_item(self, item_id: str) -> bool:
        return item_id in self.items


def served_catalog_facts(holder: BundleHolder[ServedIdentify]) -> ServedCatalogFacts:
    with holder.lease() as served:
        catalog = served.engine.catalog
    return ServedCatalogFacts(catalog.version, holder.root, catalog.index.references_of_item)


class IdentifierServicer(pb_grpc.IdentifierServicer):
    def __init__(self, holder: BundleHolder[ServedIdentify], config: EmbedGateConfig) -> None:
        self.holder = holder
        self.config = config

    def Identify(self, request: pb.IdentifyRequest, context: grpc.ServicerContext) -> pb.IdentifyResponse:  # noqa: N802
        left = context.time_remaining()
        left = self.config.default_deadline_seconds if left is None or left > 1e6 else left
        domain_request = convert.from_proto_identify_request(
            request, left - self.config.rerank_margin_seconds
        )
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        with self.holder.lease() as served:  # one catalog version throughout
            answer = served.engine.identify(
                domain_request,
                embed=lambda images: served.batcher.submit(images, domain_request.deadline, cancelled),
                cancelled=cancelled,
            )
        _observe(answer, domain_request.policy)
        return convert.to_proto_identification(answer)

    def CatalogInfo(  # noqa: N802
        self, request: pb.CatalogInfoRequest, context: grpc.ServicerContext
    ) -> pb.CatalogInfoResponse:
        with self.holder.lease() as served:
            engine = served.engine
        manifest = engine.catalog.manifest
        return pb.CatalogInfoResponse(
            catalog_version=engine.catalog.version,
            created_at=manifest.created_at,
            item_count=engine.catalog.index.item_count,
            reference_count=manifest.content.reference_count,
            embedder_backend=manifest.content.embedder.backend,
            scorer_backend=manifest.content.scorer.backend,
            dimension=manifest.content.dimension,
            gate_loaded=engine.catalog.gate is not None,
            rerank_pool_size=engine.catalog.pool_size,
        )


def create_server(config: EmbedGateConfig) -> RunningServer:
    """Load and warm the catalog, connect to the re-ranker, then start serving (SERVING once ready)."""
    feedback = None  # a bad DSN is refused before any catalog is loaded
    if config.feedback_store:
        feedback = FeedbackDesk(open_store(config.feedback_store), lambda: served_catalog_facts(holder))
        log.warning("%s: recording feedback in the %s", SERVICE, feedback.store.describe())
    reranker = GrpcReranker(config.reranker, tls=config.reranker_tls)
    holder = BundleHolder(
        SERVICE,
        config.bundle,
        lambda b: _load(b, config, reranker),
        on_swap=lambda served: publish_catalog_metrics(SERVICE, served),
    )
    running = start_catalog_service(
        holder,
        config,
        lambda server: pb_grpc.add_IdentifierServicer_to_server(IdentifierServicer(holder, config), server),
        SERVICE_NAMES,
        feedback,
    )

    stop_catalog_service = running.on_stop

    def close() -> None:
        stop_catalog_service()
        reranker.close()

    running.on_stop = close
    return running


def serve(config: EmbedGateConfig, metrics_port: int | None = None) -> None:
    serve_until_signalled("embed-gate", create_server(config), config, metrics_port)
