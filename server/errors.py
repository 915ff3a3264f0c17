"""Which exceptions are the client's fault, and the HTTP status each maps to."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from client.contract import DemoError, ObservationError
from client.wire import WireError
from retrieval_store.store import (
    DemoNotFound,
    IdempotencyConflict,
    InvalidTaskId,
    StoreFull,
    StoreUnavailable,
    TaskNotFound,
)
from server.batching import ServerBusy
from server.inference import TaskSelectionError

log = logging.getLogger("ricl.server")

# Most specific first: TaskNotFound is also a KeyError, InvalidTaskId a ValueError.
CLIENT_ERRORS: tuple[tuple[type[Exception], int, str], ...] = (
    (TaskNotFound, 404, "unknown_task"),
    (DemoNotFound, 404, "unknown_demo"),
    (InvalidTaskId, 422, "invalid_task_id"),
    (StoreFull, 409, "store_full"),
    (IdempotencyConflict, 409, "idempotency_conflict"),
    (StoreUnavailable, 503, "store_unavailable"),
    (TaskSelectionError, 404, "no_task"),
    (WireError, 400, "malformed_message"),
    (ObservationError, 422, "bad_observation"),
    (DemoError, 422, "bad_demo"),
    (ServerBusy, 503, "busy"),
)
CLIENT_ERROR_TYPES = tuple(exc for exc, _, _ in CLIENT_ERRORS)
RETRY_AFTER_S = 5  # what a 503 tells the client to wait before retrying


class ErrorBody(BaseModel):
    """Every error: a message saying what is wrong and how to fix it.

    FastAPI's own request validation gives a list of problems instead of a string.
    """

    detail: str | list[dict[str, Any]]


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": text}
    for status, text in [
        (400, "malformed body, or a '.' / '..' path segment"),
        (401, "missing or wrong API key"),
        (404, "unknown task or demo"),
        (408, "the body did not arrive within RICL_BODY_TIMEOUT_S"),
        (409, "the server is at its task limit, or an Idempotency-Key reused for another body"),
        (413, "body over the size limit"),
        (422, "invalid task id, observation or demo"),
        (
            503,
            "inference queue full, connection or upload limit reached, or the machine short "
            "of a resource (disk, memory, file descriptors): retry after a back-off",
        ),
    ]
}


def classify(exc: Exception) -> tuple[int, str]:
    for exc_type, status, kind in CLIENT_ERRORS:
        if isinstance(exc, exc_type):
            return status, kind
    return 500, "internal"


def install_handlers(app: FastAPI) -> None:
    async def client_error(request: Request, exc: Exception) -> JSONResponse:
        status, kind = classify(exc)
        request.app.state.ricl.metrics.errors.labels(kind).inc()
        headers = {"Retry-After": str(RETRY_AFTER_S)} if status == 503 else None
        return JSONResponse({"detail": str(exc)}, status_code=status, headers=headers)

    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error on %s %s", request.method, request.url.path)
        request.app.state.ricl.metrics.errors.labels("internal").inc()
        return JSONResponse(
            {"detail": "internal server error; see the server log"}, status_code=500
        )

    for exc_type in CLIENT_ERROR_TYPES:
        app.add_exception_handler(exc_type, client_error)
    app.add_exception_handler(Exception, internal_error)
