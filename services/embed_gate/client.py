"""A small Identifier client, as warehouse control software would use it."""

from __future__ import annotations

from roboeye.answers import Identification, IdentifyRequest
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert
from services.common.server import client_options
from services.common.tls import ChannelTls, secure_or_insecure_channel


class IdentifierClient:
    def __init__(self, target: str, timeout: float = 10.0, tls: ChannelTls | None = None) -> None:
        self.timeout = timeout
        self.channel = secure_or_insecure_channel(
            target, tls, client_options(pb.DESCRIPTOR.services_by_name["Identifier"].full_name)
        )
        self.stub = pb_grpc.IdentifierStub(self.channel)

    def identify(self, request: IdentifyRequest) -> Identification:
        response = self.stub.Identify(convert.to_proto_identify_request(request), timeout=self.timeout)
        return convert.from_proto_identification(response)

    def catalog_info(self) -> pb.CatalogInfoResponse:
        return self.stub.CatalogInfo(pb.CatalogInfoRequest(), timeout=self.timeout)

    def close(self) -> None:
        self.channel.close()
