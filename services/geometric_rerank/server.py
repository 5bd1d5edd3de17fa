"""``roboeye serve rerank``: the Reranker servicer and its server."""

from __future__ import annotations

import logging
from pathlib import Path

import grpc

from roboeye.images import ImageLimits, decode_image
from roboeye.rerank import RerankCatalog, RerankEngine
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.server import RunningServer, start_server

log = logging.getLogger(__name__)
SERVICE_NAMES = [pb.DESCRIPTOR.services_by_name["Reranker"].full_name]


class RerankerServicer(pb_grpc.RerankerServicer):
    def __init__(self, engine: RerankEngine, limits: ImageLimits | None = None) -> None:
        self.engine = engine
        self.limits = limits or ImageLimits()

    def Rerank(self, request: pb.RerankRequest, context: grpc.ServicerContext) -> pb.RerankResponse:  # noqa: N802
        images = [decode_image(v, self.limits, f"view {i + 1}") for i, v in enumerate(request.views)]
        scores = self.engine.rerank(request.catalog_version, images, list(request.reference_ids))
        return pb.RerankResponse(catalog_version=self.engine.catalog.version, scores=scores.tolist())


def create_server(bundle: Path, address: str = "127.0.0.1:0") -> RunningServer:
    """Load the bundle's references, then start serving (SERVING once loaded)."""
    engine = RerankEngine(RerankCatalog.load(bundle))
    running = start_server(
        address, lambda s: pb_grpc.add_RerankerServicer_to_server(RerankerServicer(engine), s), SERVICE_NAMES
    )
    log.info("re-ranker serving catalog %s on port %d", engine.catalog.version, running.port)
    return running


def serve(bundle: Path, port: int, host: str = "127.0.0.1") -> None:
    running = create_server(bundle, f"{host}:{port}")
    print(f"rerank: serving catalog {Path(bundle)} on {host}:{running.port}", flush=True)
    running.run_until_signalled()
