"""``roboeye serve embed-gate``: the Identifier servicer and its server."""

from __future__ import annotations

import logging
from pathlib import Path

import grpc

from roboeye.identify import IdentifyCatalog, IdentifyEngine, IdentifySettings
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert
from services.common.server import RunningServer, start_server
from services.embed_gate.remote_reranker import GrpcReranker

log = logging.getLogger(__name__)
SERVICE_NAMES = [pb.DESCRIPTOR.services_by_name["Identifier"].full_name]


class IdentifierServicer(pb_grpc.IdentifierServicer):
    def __init__(self, engine: IdentifyEngine) -> None:
        self.engine = engine

    def Identify(self, request: pb.IdentifyRequest, context: grpc.ServicerContext) -> pb.IdentifyResponse:  # noqa: N802
        domain_request = convert.from_proto_identify_request(request, context.time_remaining())
        return convert.to_proto_identification(self.engine.identify(domain_request))

    def CatalogInfo(  # noqa: N802
        self, request: pb.CatalogInfoRequest, context: grpc.ServicerContext
    ) -> pb.CatalogInfoResponse:
        catalog = self.engine.catalog
        data = catalog.manifest.data
        return pb.CatalogInfoResponse(
            catalog_version=catalog.version,
            created_at=data["created_at"],
            item_count=catalog.index.item_count,
            reference_count=data["reference_count"],
            embedder_backend=data["embedder"]["backend"],
            scorer_backend=data["scorer"]["backend"],
            dimension=data["dimension"],
            gate_loaded=catalog.gate is not None,
            rerank_pool_size=self.engine.pool_size,
        )


def create_server(
    bundle: Path, reranker_target: str, address: str = "127.0.0.1:0", settings: IdentifySettings | None = None
) -> RunningServer:
    """Load the catalog, connect to the re-ranker, then start serving (SERVING once loaded)."""
    engine = IdentifyEngine(IdentifyCatalog.load(bundle), GrpcReranker(reranker_target), settings)
    running = start_server(
        address,
        lambda s: pb_grpc.add_IdentifierServicer_to_server(IdentifierServicer(engine), s),
        SERVICE_NAMES,
    )
    log.info("embed-gate serving catalog %s on port %d", engine.catalog.version, running.port)
    return running


def serve(bundle: Path, port: int, reranker_target: str, host: str = "127.0.0.1") -> None:
    running = create_server(bundle, reranker_target, f"{host}:{port}")
    print(f"embed-gate: serving catalog {Path(bundle)} on {host}:{running.port}", flush=True)
    running.run_until_signalled()
