"""Protobuf <-> domain conversion for both services (one function per message direction)."""

from __future__ import annotations

import time

import numpy as np

from roboeye.errors import InvalidInputError
from roboeye.identify import Identification, IdentifyRequest, Match, RerankPolicy, StageTimings
from roboeye.v1 import roboeye_pb2 as pb

_POLICY_TO_PROTO = {
    RerankPolicy.AUTO: pb.RERANK_POLICY_AUTO,
    RerankPolicy.ALWAYS: pb.RERANK_POLICY_ALWAYS,
    RerankPolicy.NEVER: pb.RERANK_POLICY_NEVER,
}
_POLICY_FROM_PROTO = {v: k for k, v in _POLICY_TO_PROTO.items()}
_TIMING_FIELDS = [f.name for f in pb.StageTimings.DESCRIPTOR.fields]


def from_proto_identify_request(message: pb.IdentifyRequest, seconds_left: float | None) -> IdentifyRequest:
    if message.rerank_policy not in _POLICY_FROM_PROTO:
        raise InvalidInputError(f"unknown rerank_policy {message.rerank_policy}")
    return IdentifyRequest(
        views=list(message.views),
        candidate_item_ids=list(message.candidate_item_ids),
        top_k=int(message.top_k),
        policy=_POLICY_FROM_PROTO[message.rerank_policy],
        deadline=None if seconds_left is None else time.monotonic() + seconds_left,
    )


def to_proto_identify_request(request: IdentifyRequest) -> pb.IdentifyRequest:
    return pb.IdentifyRequest(
        views=request.views,
        candidate_item_ids=request.candidate_item_ids,
        top_k=request.top_k,
        rerank_policy=_POLICY_TO_PROTO[request.policy],
    )


def to_proto_identification(result: Identification) -> pb.IdentifyResponse:
    message = pb.IdentifyResponse(
        matches=[
            pb.Match(
                item_id=m.item_id,
                score=m.score,
                score_2d=m.score_2d,
                geometric_score=m.geometric_score,
                rank_2d=m.rank_2d,
                reference_id=m.reference_id,
            )
            for m in result.matches
        ],
        reranked=result.reranked,
        degraded=result.degraded,
        degraded_reason=result.degraded_reason,
        catalog_version=result.catalog_version,
        timings=pb.StageTimings(**{name: getattr(result.timings, name) for name in _TIMING_FIELDS}),
    )
    if result.gate_probability is not None:
        message.gate_probability = result.gate_probability
    return message


def from_proto_identification(message: pb.IdentifyResponse) -> Identification:
    """The client-side view of an answer (no embedding: the service does not send it)."""
    return Identification(
        matches=[
            Match(
                item_id=m.item_id,
                score=m.score,
                score_2d=m.score_2d,
                geometric_score=m.geometric_score if m.HasField("geometric_score") else None,
                rank_2d=m.rank_2d,
                reference_id=m.reference_id,
            )
            for m in message.matches
        ],
        reranked=message.reranked,
        gate_probability=message.gate_probability if message.HasField("gate_probability") else None,
        degraded=message.degraded,
        degraded_reason=message.degraded_reason,
        catalog_version=message.catalog_version,
        timings=StageTimings(**{name: getattr(message.timings, name) for name in _TIMING_FIELDS}),
        embedding=np.zeros(0, np.float32),
        ranking_2d=[m.item_id for m in sorted(message.matches, key=lambda m: m.rank_2d)],
        scores_2d=sorted((m.score_2d for m in message.matches), reverse=True),
    )
