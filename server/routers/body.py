"""Reading request bodies with a size limit (413 before the whole body is in memory).

Handlers read their bodies themselves, after the route's dependencies (the API key):
FastAPI reads and parses a body parameter before any dependency runs.
"""

from __future__ import annotations

from typing import TypeVar

from fastapi import HTTPException, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

Model = TypeVar("Model", bound=BaseModel)


async def read_body(request: Request, limit: int, what: str) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"{what} is {declared} bytes; the limit is {limit}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"{what} is over the limit of {limit} bytes")
        chunks.append(chunk)
    body = b"".join(chunks)
    if not body:
        raise HTTPException(400, f"empty body: send the {what} in the request body")
    return body


async def read_json(request: Request, model: type[Model], limit: int, what: str) -> Model:
    """A JSON body of at most `limit` bytes as `model`; errors read like FastAPI's own (422)."""
    body = await read_body(request, limit, what)
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_context=False)
        raise RequestValidationError(
            [{**error, "loc": ("body", *error["loc"])} for error in errors]
        ) from None
