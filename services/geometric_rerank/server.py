"""``roboeye serve rerank``: the Reranker servicer and its server.

It keeps the newest two catalog versions loaded, so during a catalog swap it
still answers embed-gate instances that serve the previous version; a request
for any other version is refused (FAILED_PRECONDITION), and embed-gate then
answers from 2D with ``degraded_reason="catalog_mismatch"``.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np

from roboeye.answers import StageTwoScores
from roboeye.images import ImageLimits
from roboeye.local_features import LocalFeatures
from roboeye.rerank import RerankCatalog, RerankEngine
from roboeye.stopping import check_stop
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import metrics
from services.common.batching import MicroBatcher, for_backend
from services.common.bundle_holder import BundleHolder, ServedEngine, publish_catalog_metrics
from services.common.catalog_service import (
    CatalogServiceConfig,
    serve_until_signalled,
    start_catalog_service,
    warm_up_image,
)
from services.common.convert import from_proto_view_features, to_proto_rerank_response
from services.common.server import RunningServer

log = logging.getLogger(__name__)
SERVICE = "geometric_rerank"
SERVICE_NAMES = [pb.DESCRIPTOR.services_by_name["Reranker"].full_name]


@dataclass(frozen=True)
class RerankConfig(CatalogServiceConfig):
    """``roboeye serve rerank``: the settings both services take, and the limits of one call."""

    limits: ImageLimits = ImageLimits()
    max_pairs: int = 64  # reference ids per call (at least the catalog's pool size)
    max_views: int = 3


@dataclass
class RerankJob:
    catalog_version: str
    images: list[np.ndarray | None]  # None where the features stand in for the pixels
    reference_ids: list[int]
    deadline: float | None = None  # time.monotonic(); the job stops between views and pairs past it
    cancelled: threading.Event | None = None
    features: list[LocalFeatures] | None = None  # used instead of the views' pixels where they fit
    read_text: bool = False  # read the views' words (``IdentifyCatalog.words_needed``)


ServedRerank = ServedEngine[RerankEngine]

# Stage two's parts, each call: the views' geometric preparation, the pairs, and the read of the
# views' words where it ran (the read costs most where it runs; its count is the calls that read).
_PART_SECONDS = {part: metrics.STAGE_SECONDS.labels(SERVICE, part) for part in ("prepare", "pairs", "read")}


def _observe(scores: StageTwoScores) -> None:
    _PART_SECONDS["prepare"].observe(scores.prepare_seconds)
    _PART_SECONDS["pairs"].observe(scores.pair_seconds)
    if scores.words is not None:
        _PART_SECONDS["read"].observe(scores.read_seconds)


def _run_jobs(engine: RerankEngine, jobs: list[RerankJob]) -> list[StageTwoScores | Exception]:
    results: list[StageTwoScores | Exception] = []
    for job in jobs:
        try:
            stop = functools.partial(check_stop, job.deadline, job.cancelled, "re-ranking")
            scores = engine.rerank(
                job.catalog_version, job.images, job.reference_ids, stop, job.features, job.read_text
            )
        except Exception as exc:  # one bad call must not fail its batch-mates
            results.append(exc)
            continue
        _observe(scores)
        results.append(scores)
    return results


def _load(bundle: Path, config: RerankConfig) -> ServedRerank:
    engine = RerankEngine(RerankCatalog.load(bundle), config.max_pairs, config.max_views, config.limits)
    # before the batcher's thread starts: a refused catalog leaves no thread holding it
    engine.rerank(engine.catalog.version, [warm_up_image()], [0])
    batching = for_backend(config.batching, engine.catalog.scorer.gains_from_batches)
    batcher = MicroBatcher(SERVICE, "rerank", lambda jobs: _run_jobs(engine, jobs), batching)
    return ServedRerank(engine, batcher)


class RerankerServicer(pb_grpc.RerankerServicer):
    def __init__(self, holder: BundleHolder[ServedRerank], config: RerankConfig) -> None:
        self.holder = holder
        self.config = config

    def Rerank(self, request: pb.RerankRequest, context: grpc.ServicerContext) -> pb.RerankResponse:  # noqa: N802
        left = context.time_remaining()
        deadline = None if left is None or left > 1e6 else time.monotonic() + left
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        version, ids = request.catalog_version, list(request.reference_ids)
        with self.holder.lease(version) as served:  # another version: CatalogMismatchError
            served.engine.validate(version, len(request.views), ids)  # before any decode
            features = from_proto_view_features(
                list(request.view_features), len(request.views), served.engine.feature_layout
            )
            if served.engine.needs_pixels(features, request.read_text):
                images: list[np.ndarray | None] = served.engine.decode_views(request.views, deadline)
            else:
                images = [None] * len(request.views)
            job = RerankJob(version, images, ids, deadline, cancelled, features, request.read_text)
            scores = served.batcher.submit(job, deadline, cancelled)
        return to_proto_rerank_response(served.manifest.version, scores)


def create_server(config: RerankConfig) -> RunningServer:
    """Load and warm the bundle's references, then start serving (SERVING once ready)."""
    holder = BundleHolder(
        SERVICE,
        config.bundle,
        lambda b: _load(b, config),
        keep=2,
        on_swap=lambda served: publish_catalog_metrics(SERVICE, served),
    )
    return start_catalog_service(
        holder,
        config,
        lambda server: pb_grpc.add_RerankerServicer_to_server(RerankerServicer(holder, config), server),
        SERVICE_NAMES,
    )


def serve(config: RerankConfig, metrics_port: int | None = None) -> None:
    serve_until_signalled("rerank", create_server(config), config, metrics_port)
