"""The Reranker protocol over gRPC: how embed-gate reaches the geometric_rerank service."""

from __future__ import annotations

from collections.abc import Sequence

import grpc

from roboeye.answers import StageTwoScores
from roboeye.errors import CatalogMismatchError, InvalidInputError, RerankFailedError
from roboeye.rerank import QueryViews
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.convert import from_proto_rerank_response, to_proto_view_features
from services.common.server import client_options
from services.common.tls import ChannelTls, secure_or_insecure_channel

RERANKER_SERVICE = pb.DESCRIPTOR.services_by_name["Reranker"].full_name
TIMEOUT_WITHOUT_DEADLINE = 5.0  # seconds a call gets when its caller set no deadline (``timeout`` None)

_REASONS = {
    grpc.StatusCode.UNAVAILABLE: "reranker_unavailable",
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline",
    grpc.StatusCode.RESOURCE_EXHAUSTED: "reranker_overloaded",
}


class GrpcReranker:
    def __init__(self, target: str, tls: ChannelTls | None = None) -> None:
        self.target = target
        self.channel = secure_or_insecure_channel(target, tls, client_options(RERANKER_SERVICE))
        self.stub = pb_grpc.RerankerStub(self.channel)

    def rerank(
        self,
        catalog_version: str,
        views: QueryViews,
        reference_ids: Sequence[int],
        timeout: float | None,
        read_text: bool = False,
    ) -> StageTwoScores:
        request = pb.RerankRequest(
            catalog_version=catalog_version,
            views=views.encoded,
            reference_ids=reference_ids,
            view_features=to_proto_view_features(views.features),
            read_text=read_text,
        )
        try:
            response = self.stub.Rerank(
                request, timeout=timeout if timeout is not None else TIMEOUT_WITHOUT_DEADLINE
            )
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.FAILED_PRECONDITION:
                raise CatalogMismatchError(exc.details()) from None
            raise RerankFailedError(
                _REASONS.get(code, "reranker_error"),
                f"re-ranker at {self.target}: {code.name}: {exc.details()}",
            ) from None
        try:
            return from_proto_rerank_response(response, len(reference_ids))
        except InvalidInputError as exc:
            raise RerankFailedError("reranker_error", f"re-ranker at {self.target}: {exc}") from None

    def close(self) -> None:
        self.channel.close()
