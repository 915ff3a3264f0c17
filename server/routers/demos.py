"""Demos of a task: upload (msgpack or npz), list, delete."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from retrieval_store.store import StoredDemo
from server.auth import require_api_key
from server.demo_upload import (
    UploadIdentity,
    idempotency_key_problem,
    parse_demo_body,
    store_upload,
    uploads_busy_message,
)
from server.errors import RETRY_AFTER_S
from server.routers.body import read_body
from server.state import ServerState, StateDep

router = APIRouter(
    prefix="/v1/tasks/{task_id}/demos", tags=["demos"], dependencies=[Depends(require_api_key)]
)


@router.post("", status_code=201)
async def upload_demo(task_id: str, request: Request, state: StateDep) -> dict[str, Any]:
    """Body: one episode as `application/msgpack` (openpi encoding) or `application/x-npz`.

    Send an `Idempotency-Key` header (any unique string per demo, e.g. a UUID) to make a
    retry safe: a second upload with the same key returns the demo the first one stored."""
    incarnation = state.store.get(task_id).info.incarnation  # 404 before reading a large body
    key = _idempotency_key(request)
    if not state.upload_slots.acquire(blocking=False):
        raise HTTPException(
            503, uploads_busy_message(RETRY_AFTER_S), headers={"Retry-After": str(RETRY_AFTER_S)}
        )
    try:
        body = await read_body(request, state.settings.max_demo_bytes, "demo upload")
        upload = _Upload(task_id, incarnation, key, body, request.headers.get("content-type", ""))
        stored = await run_in_threadpool(_store, state, upload)
    finally:
        state.upload_slots.release()
    state.refresh_gauges()
    return {
        "task_id": task_id,
        "demo_id": stored.demo_id,
        "steps": stored.steps,
        "created_at": stored.created_at,
    }


@dataclass(frozen=True)
class _Upload:
    task_id: str
    incarnation: str  # the task's when the request arrived: a re-created task refuses it
    key: str | None
    body: bytes
    content_type: str


def _idempotency_key(request: Request) -> str | None:
    key = request.headers.get("idempotency-key")
    if (problem := idempotency_key_problem(key)) is not None:
        raise HTTPException(422, problem)
    return key


def _store(state: ServerState, upload: _Upload) -> StoredDemo:
    """In a worker thread: decoding and inflating, resizing and embedding are CPU-bound."""
    digest = hashlib.sha256(upload.body).hexdigest() if upload.key else ""
    settings = state.settings
    identity = UploadIdentity(upload.task_id, upload.incarnation, upload.key, digest)
    return store_upload(
        state.store,
        identity,
        lambda: parse_demo_body(
            upload.body,
            upload.content_type,
            settings.max_demo_steps,
            stored_side=state.encoder.image_size,
            max_image_side=settings.max_image_side,
        ),
    )


@router.get("")
def list_demos(task_id: str, state: StateDep) -> dict[str, Any]:
    buffer = state.store.get(task_id)
    return {
        "task_id": task_id,
        "demos": [
            {"demo_id": d.demo_id, "steps": d.steps, "created_at": d.created_at}
            for d in buffer.demos
        ],
    }


@router.delete("/{demo_id}")
def delete_demo(task_id: str, demo_id: str, state: StateDep) -> dict[str, Any]:
    state.store.delete_demo(task_id, demo_id)
    state.refresh_gauges()
    return {"deleted": demo_id, "task_id": task_id}
