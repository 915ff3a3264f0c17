"""Demos of a task: upload (msgpack or npz), list, delete."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from retrieval_store.store import StoredDemo
from server.auth import require_api_key
from server.demo_upload import parse_demo_body
from server.errors import RETRY_AFTER_S
from server.routers.body import read_body
from server.state import ServerState, StateDep

router = APIRouter(
    prefix="/v1/tasks/{task_id}/demos", tags=["demos"], dependencies=[Depends(require_api_key)]
)

IDEMPOTENCY_KEY_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")


@router.post("", status_code=201)
async def upload_demo(task_id: str, request: Request, state: StateDep) -> dict[str, Any]:
    """Body: one episode as `application/msgpack` (openpi encoding) or `application/x-npz`.

    Send an `Idempotency-Key` header (any unique string per demo, e.g. a UUID) to make a
    retry safe: a second upload with the same key returns the demo the first one stored."""
    incarnation = state.store.get(task_id).info.incarnation  # 404 before reading a large body
    key = _idempotency_key(request)
    if not state.upload_slots.acquire(blocking=False):
        raise HTTPException(
            503,
            "busy: the server is storing as many demo uploads as it takes at once; "
            f"retry in {RETRY_AFTER_S} s",
            headers={"Retry-After": str(RETRY_AFTER_S)},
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
    if key is not None and not IDEMPOTENCY_KEY_RE.fullmatch(key):
        raise HTTPException(
            422, "Idempotency-Key must be 1-128 characters of A-Z, a-z, 0-9, '.', '_', ':', '-'"
        )
    return key


def _store(state: ServerState, upload: _Upload) -> StoredDemo:
    """In a worker thread: decoding and inflating, resizing and embedding are CPU-bound."""
    digest = hashlib.sha256(upload.body).hexdigest() if upload.key else ""
    if upload.key and (found := state.store.find_upload(upload.task_id, upload.key, digest)):
        return found
    settings = state.settings
    demo = parse_demo_body(
        upload.body,
        upload.content_type,
        settings.max_demo_steps,
        stored_side=state.encoder.image_size,
        max_image_side=settings.max_image_side,
    )
    return state.store.add_demo(
        upload.task_id,
        demo,
        incarnation=upload.incarnation,
        idempotency_key=upload.key,
        body_digest=digest,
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
