"""Protobuf <-> domain conversion for both services (one function per message direction)."""

from __future__ import annotations

import enum
import time
from typing import Any

import numpy as np

from roboeye.answers import (
    Ambiguity,
    Identification,
    IdentifyRequest,
    Match,
    RerankPolicy,
    StageTimings,
    StageTwoScores,
    Verdict,
)
from roboeye.errors import InvalidInputError
from roboeye.feedback import AnswerSeen, Feedback, Receipt
from roboeye.local_features import FeatureLayout, LocalFeatures
from roboeye.text import TextMatch
from roboeye.v1 import roboeye_pb2 as pb


def _to_proto_enum(domain: type[enum.Enum], wire: Any, prefix: str) -> dict[Any, int]:
    """Each member of ``domain`` -> the value of ``wire`` (a proto enum) named ``PREFIX_MEMBER``."""
    return {member: wire.Value(f"{prefix}_{member.name}") for member in domain}


_POLICY_TO_PROTO = _to_proto_enum(RerankPolicy, pb.RerankPolicy, "RERANK_POLICY")
_POLICY_FROM_PROTO = {v: k for k, v in _POLICY_TO_PROTO.items()}
_VERDICT_TO_PROTO = _to_proto_enum(Verdict, pb.Verdict, "VERDICT")
_VERDICT_FROM_PROTO = {v: k for k, v in _VERDICT_TO_PROTO.items()}
_AMBIGUITY_TO_PROTO = _to_proto_enum(Ambiguity, pb.Ambiguity, "AMBIGUITY")
_AMBIGUITY_FROM_PROTO = {v: k for k, v in _AMBIGUITY_TO_PROTO.items()}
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
        min_confidence=message.min_confidence if message.HasField("min_confidence") else None,
    )


def to_proto_identify_request(request: IdentifyRequest) -> pb.IdentifyRequest:
    return pb.IdentifyRequest(
        views=request.views,
        candidate_item_ids=request.candidate_item_ids,
        top_k=request.top_k,
        rerank_policy=_POLICY_TO_PROTO[request.policy],
        min_confidence=request.min_confidence,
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
                text_score=m.text_score,
                matched_words=m.matched_words,
                contradicting_words=m.contradicting_words,
            )
            for m in result.matches
        ],
        reranked=result.reranked,
        degraded=result.degraded,
        degraded_reason=result.degraded_reason,
        catalog_version=result.catalog_version,
        timings=pb.StageTimings(**{name: getattr(result.timings, name) for name in _TIMING_FIELDS}),
        confidence=result.confidence,
        verdict=_VERDICT_TO_PROTO[result.verdict],
        ambiguous_item_ids=result.ambiguous_item_ids,
        confidence_threshold=result.confidence_threshold,
        another_view_may_settle=result.another_view_may_settle,
        ambiguity=_AMBIGUITY_TO_PROTO[result.ambiguity],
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
                text_score=m.text_score if m.HasField("text_score") else None,
                matched_words=list(m.matched_words),
                contradicting_words=list(m.contradicting_words),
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
        verdict=_VERDICT_FROM_PROTO.get(message.verdict, Verdict.UNSPECIFIED),  # a newer server's verdict
        confidence=message.confidence if message.HasField("confidence") else None,
        confidence_threshold=(
            message.confidence_threshold if message.HasField("confidence_threshold") else None
        ),
        ambiguous_item_ids=list(message.ambiguous_item_ids),
        another_view_may_settle=message.another_view_may_settle,
        ambiguity=_AMBIGUITY_FROM_PROTO.get(message.ambiguity, Ambiguity.UNSPECIFIED),  # a newer server's
    )


def to_proto_view_features(features: list[LocalFeatures] | None) -> list[pb.ViewFeatures]:
    return [
        pb.ViewFeatures(
            extractor=f.layout.extractor,
            points=np.ascontiguousarray(f.points, "<f4").tobytes(),
            descriptors=np.ascontiguousarray(f.descriptors, _wire_dtype(f.layout)).tobytes(),
        )
        for f in features or []
    ]


def from_proto_view_features(
    messages: list[pb.ViewFeatures], views: int, layout: FeatureLayout | None
) -> list[LocalFeatures] | None:
    """The views' local features in ``layout`` (the receiving scorer's), or None when none were sent,
    the scorer takes none or another extractor made them; sizes that do not add up are INVALID_ARGUMENT."""
    if not messages:
        return None
    if len(messages) != views:
        raise InvalidInputError(f"got local features for {len(messages)} views, the request has {views}")
    if layout is None or any(m.extractor != layout.extractor for m in messages):
        return None
    dtype, width = _wire_dtype(layout), layout.descriptor_width
    features = []
    for i, m in enumerate(messages, start=1):
        count = len(m.points) // 8
        if len(m.points) % 8 or len(m.descriptors) != dtype.itemsize * width * count or (
            count > layout.max_keypoints
        ):
            raise InvalidInputError(
                f"view {i}: local features of {len(m.points)} point bytes and {len(m.descriptors)} "
                f"descriptor bytes are not N (x, y) float32 pairs and N x {width} {layout.descriptor_dtype}, "
                f"N <= {layout.max_keypoints}"
            )
        points = np.frombuffer(m.points, "<f4").reshape(count, 2).astype(np.float32)
        if not np.isfinite(points).all():
            raise InvalidInputError(f"view {i}: local feature points are not finite")
        descriptors = np.frombuffer(m.descriptors, dtype).reshape(count, width)
        descriptors = descriptors.astype(layout.descriptor_dtype, copy=False)  # native byte order
        features.append(LocalFeatures(layout, points, descriptors))
    return features


def _wire_dtype(layout: FeatureLayout) -> np.dtype:
    """The descriptors' dtype on the wire: the layout's, little-endian."""
    return np.dtype(layout.descriptor_dtype).newbyteorder("<")


def to_proto_rerank_response(catalog_version: str, scores: StageTwoScores) -> pb.RerankResponse:
    return pb.RerankResponse(
        catalog_version=catalog_version,
        scores=scores.geometric.tolist(),
        text_read=scores.text is not None,
        item_text=[
            pb.ItemText(
                item_id=item_id,
                score=match.score,
                matched_words=match.matched,
                contradicting_words=match.contradicting,
            )
            for item_id, match in (scores.text or {}).items()
        ],
    )


def from_proto_rerank_response(message: pb.RerankResponse, references: int) -> StageTwoScores:
    """The re-ranker's scores; a count that does not match the references asked for is refused."""
    if len(message.scores) != references:
        raise InvalidInputError(f"got {len(message.scores)} scores for {references} references")
    text = None
    if message.text_read:
        text = {
            t.item_id: TextMatch(float(t.score), tuple(t.matched_words), tuple(t.contradicting_words))
            for t in message.item_text
        }
    return StageTwoScores(np.asarray(message.scores, np.float32), text)


def from_proto_feedback(message: pb.FeedbackRequest) -> Feedback:
    if message.verdict not in _VERDICT_FROM_PROTO:
        raise InvalidInputError(f"unknown verdict {message.verdict}")
    answer = AnswerSeen(
        catalog_version=message.catalog_version,
        item_ids=tuple(message.answered_item_ids),
        verdict=_VERDICT_FROM_PROTO[message.verdict],
        confidence=message.confidence if message.HasField("confidence") else None,
    )
    return Feedback(
        views=tuple(message.views),
        answer=answer,
        true_item_id=message.true_item_id,
        new_item=message.new_item,
        station_id=message.station_id,
        request_id=message.request_id,
    )


def to_proto_feedback(feedback: Feedback) -> pb.FeedbackRequest:
    answer = feedback.answer
    return pb.FeedbackRequest(
        views=feedback.views,
        catalog_version=answer.catalog_version,
        answered_item_ids=answer.item_ids,
        verdict=_VERDICT_TO_PROTO[answer.verdict],
        confidence=answer.confidence,
        true_item_id=feedback.true_item_id,
        new_item=feedback.new_item,
        station_id=feedback.station_id,
        request_id=feedback.request_id,
    )


def to_proto_receipt(receipt: Receipt) -> pb.FeedbackResponse:
    return pb.FeedbackResponse(record_id=receipt.record_id, created=receipt.created)
