"""Which gRPC status each refusal gets, and the API-key check on every call but health's
and reflection's.

The refusals are server.errors' table (the same exceptions, the same messages); only the
status differs: each kind of refusal there maps to one gRPC code here.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any, NoReturn, TypeVar

import grpc

from server.auth import AUTH_DETAIL, key_is_valid
from server.errors import classify
from server.metrics import Metrics

log = logging.getLogger("ricl.server")
T = TypeVar("T")


class InvalidArgument(ValueError):
    """A request only gRPC can get wrong (a part of a stream out of order, a bad key)."""


class TooLarge(ValueError):
    """More bytes than a limit of /v1/info allows (REST's 413)."""


class TooSlow(TimeoutError):
    """A stream that did not arrive within RICL_BODY_TIMEOUT_S (REST's 408)."""


# Refusals of the gRPC face alone, before server.errors' table is asked.
RPC_ERRORS: tuple[tuple[type[Exception], grpc.StatusCode, str], ...] = (
    (InvalidArgument, grpc.StatusCode.INVALID_ARGUMENT, "bad_request"),
    (TooLarge, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large"),
    (TooSlow, grpc.StatusCode.DEADLINE_EXCEEDED, "timeout"),
)

CODES: dict[str, grpc.StatusCode] = {
    "unknown_task": grpc.StatusCode.NOT_FOUND,
    "unknown_demo": grpc.StatusCode.NOT_FOUND,
    "no_task": grpc.StatusCode.NOT_FOUND,
    "invalid_task_id": grpc.StatusCode.INVALID_ARGUMENT,
    "malformed_message": grpc.StatusCode.INVALID_ARGUMENT,
    "bad_observation": grpc.StatusCode.INVALID_ARGUMENT,
    "bad_demo": grpc.StatusCode.INVALID_ARGUMENT,
    "store_full": grpc.StatusCode.RESOURCE_EXHAUSTED,
    "busy": grpc.StatusCode.RESOURCE_EXHAUSTED,
    "idempotency_conflict": grpc.StatusCode.ALREADY_EXISTS,
    "store_unavailable": grpc.StatusCode.UNAVAILABLE,
}
INTERNAL_DETAIL = "internal server error; see the server log"
# Open with API keys set, as /healthz and /docs are: probes and grpcurl's `list`.
OPEN_SERVICES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


async def abort(
    context: grpc.aio.ServicerContext, exc: Exception, metrics: Metrics, where: str
) -> NoReturn:
    """End the call with the status and message ``exc`` gets (server.errors' table); an
    exception no table knows is logged and answered INTERNAL without its text."""
    code, kind = status_of(exc)
    metrics.errors.labels(kind).inc()
    if code is grpc.StatusCode.INTERNAL:
        log.error("gRPC %s failed", where, exc_info=exc)
        await context.abort(code, INTERNAL_DETAIL)
    await context.abort(code, str(exc))


def status_of(exc: Exception) -> tuple[grpc.StatusCode, str]:
    """The gRPC code and the metrics' error kind of a refusal."""
    for exc_type, code, kind in RPC_ERRORS:
        if isinstance(exc, exc_type):
            return code, kind
    _, kind = classify(exc)
    return CODES.get(kind, grpc.StatusCode.INTERNAL), kind


async def answered(
    context: grpc.aio.ServicerContext, metrics: Metrics, method: str, work: Awaitable[T]
) -> T:
    """``work``'s result, counted as answered; any refusal ends the call (``abort``)."""
    try:
        result = await work
    except Exception as exc:
        await abort(context, exc, metrics, method)
    metrics.requests.labels(f"grpc {method}", "OK").inc()
    return result


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for a call without ``authorization: Api-Key <key>`` when keys are set."""

    def __init__(self, keys: frozenset[str], on_refused: Callable[[], None]) -> None:
        self.keys = keys
        self.on_refused = on_refused

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or self._allowed(details):
            return handler
        self.on_refused()
        return _refusing(handler)

    def _allowed(self, details: grpc.HandlerCallDetails) -> bool:
        if not self.keys or details.method.startswith(OPEN_SERVICES):
            return True
        metadata = {key: value for key, value in details.invocation_metadata or ()}
        return key_is_valid(metadata, self.keys)


async def _unauthenticated(request: Any, context: grpc.aio.ServicerContext) -> None:
    await context.abort(grpc.StatusCode.UNAUTHENTICATED, AUTH_DETAIL)


def _refusing(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that refuses the call."""
    kinds = {
        "unary_unary": grpc.unary_unary_rpc_method_handler,
        "unary_stream": grpc.unary_stream_rpc_method_handler,
        "stream_unary": grpc.stream_unary_rpc_method_handler,
        "stream_stream": grpc.stream_stream_rpc_method_handler,
    }
    for kind, make in kinds.items():
        if getattr(handler, kind) is not None:
            return make(
                _unauthenticated,
                request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer,
            )
    raise ValueError(f"a method handler of no known kind: {handler!r}")
