"""The Admin service both servers expose: Reload swaps in a newly published catalog."""

from __future__ import annotations

from pathlib import Path

import grpc

from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.catalog_holder import CatalogHolder

ADMIN_SERVICE = pb.DESCRIPTOR.services_by_name["Admin"].full_name


class AdminServicer(pb_grpc.AdminServicer):
    def __init__(self, holder: CatalogHolder) -> None:
        self.holder = holder

    def Reload(self, request: pb.ReloadRequest, context: grpc.ServicerContext) -> pb.ReloadResponse:  # noqa: N802
        previous, current, changed = self.holder.reload(Path(request.bundle) if request.bundle else None)
        return pb.ReloadResponse(previous_version=previous, catalog_version=current, changed=changed)
