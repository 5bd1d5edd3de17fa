"""The Reranker protocol over gRPC: how embed-gate reaches the geometric_rerank service."""

from __future__ import annotations

from collections.abc import Sequence

import grpc
import numpy as np

from roboeye.errors import CatalogMismatchError, RerankFailedError
from roboeye.rerank import QueryViews
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.convert import to_proto_view_features
from services.common.server import client_options
from services.common.tls import ChannelTls, secure_or_insecure_channel

RERANKER_SERVICE = pb.DESCRIPTOR.services_by_name["Reranker"].full_name

_REASONS = {
    grpc.StatusCode.UNAVAILABLE: "reranker_unavailable",
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline",
    grpc.StatusCode.RESOURCE_EXHAUSTED: "reranker_overloaded",
}


class GrpcReranker:
    def __init__(self, target: str, default_timeout: float = 5.0, tls: ChannelTls | None = None) -> None:
        self.target = target
        self.default_timeout = default_timeout
        self.channel = secure_or_insecure_channel(target, tls, client_options(RERANKER_SERVICE))
        self.stub = pb_grpc.RerankerStub(self.channel)

    def rerank(
        self, catalog_version: str, views: QueryViews, reference_ids: Sequence[int], timeout: float | None
    ) -> np.ndarray:
        request = pb.RerankRequest(
            catalog_version=catalog_version,
            views=views.encoded,
            reference_ids=reference_ids,
            view_features=to_proto_view_features(views.features),
        )
        try:
            response = self.stub.Rerank(
                request, timeout=timeout if timeout is not None else self.default_timeout
            )
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.FAILED_PRECONDITION:
                raise CatalogMismatchError(exc.details()) from None
            raise RerankFailedError(
                _REASONS.get(code, "reranker_error"),
                f"re-ranker at {self.target}: {code.name}: {exc.details()}",
            ) from None
        if len(response.scores) != len(reference_ids):
            raise RerankFailedError(
                "reranker_error",
                f"re-ranker returned {len(response.scores)} scores for {len(reference_ids)} pairs",
            )
        return np.asarray(response.scores, np.float32)

    def close(self) -> None:
        self.channel.close()
