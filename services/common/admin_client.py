"""A small client of the Admin service (its own listener; mutual TLS off loopback)."""

from __future__ import annotations

from roboeye.feedback import Feedback, Receipt
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert
from services.common.server import client_options
from services.common.tls import ChannelTls, secure_or_insecure_channel


class AdminClient:
    def __init__(self, target: str, timeout: float = 30.0, tls: ChannelTls | None = None) -> None:
        self.timeout = timeout
        admin = pb.DESCRIPTOR.services_by_name["Admin"].full_name
        self.channel = secure_or_insecure_channel(target, tls, client_options(admin))
        self.stub = pb_grpc.AdminStub(self.channel)

    def record_feedback(self, feedback: Feedback) -> Receipt:
        """Record ``feedback``; UNAVAILABLE is retried (within the timeout), safely when it carries a
        request id: the service writes a request id once."""
        response = self.stub.RecordFeedback(convert.to_proto_feedback(feedback), timeout=self.timeout)
        return Receipt(int(response.record_id), response.created)

    def close(self) -> None:
        self.channel.close()
