"""The one mapping from domain errors to gRPC status codes, applied by a server interceptor."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import grpc

from roboeye.errors import (
    BundleError,
    CancelledError,
    CatalogMismatchError,
    CheckpointError,
    DeadlineExceededError,
    InvalidInputError,
    NotFoundError,
    OverloadedError,
    RoboEyeError,
    UnavailableError,
    UnsupportedError,
)

log = logging.getLogger(__name__)

_CODES: list[tuple[type[RoboEyeError], grpc.StatusCode]] = [
    (InvalidInputError, grpc.StatusCode.INVALID_ARGUMENT),
    (NotFoundError, grpc.StatusCode.NOT_FOUND),
    (OverloadedError, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (UnavailableError, grpc.StatusCode.UNAVAILABLE),
    (BundleError, grpc.StatusCode.UNAVAILABLE),
    (CheckpointError, grpc.StatusCode.UNAVAILABLE),
    (CatalogMismatchError, grpc.StatusCode.FAILED_PRECONDITION),
    (DeadlineExceededError, grpc.StatusCode.DEADLINE_EXCEEDED),
    (CancelledError, grpc.StatusCode.CANCELLED),
    (UnsupportedError, grpc.StatusCode.UNIMPLEMENTED),
]


def status_code_for(error: RoboEyeError) -> grpc.StatusCode:
    for error_type, code in _CODES:
        if isinstance(error, error_type):
            return code
    return grpc.StatusCode.INTERNAL


class DomainErrorInterceptor(grpc.ServerInterceptor):
    """Turns a domain error raised by a unary handler into its status code; anything else is INTERNAL."""

    def intercept_service(self, continuation: Callable, handler_call_details: grpc.HandlerCallDetails) -> Any:
        handler = continuation(handler_call_details)
        if handler is None or handler.unary_unary is None:
            return handler
        behaviour = handler.unary_unary
        method = handler_call_details.method

        def guarded(request: Any, context: grpc.ServicerContext) -> Any:
            try:
                return behaviour(request, context)
            except RoboEyeError as exc:
                code = status_code_for(exc)
                log.warning("%s from %s -> %s: %s", method, context.peer(), code.name, exc)
                context.abort(code, str(exc))
            except Exception:
                log.exception("%s failed", method)
                context.abort(grpc.StatusCode.INTERNAL, "internal error; see the server log")

        return grpc.unary_unary_rpc_method_handler(
            guarded,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )
