"""Demos of a task: upload (msgpack or npz), list, delete."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from server.auth import require_api_key
from server.demo_upload import parse_demo_body
from server.routers.body import read_body
from server.state import StateDep

router = APIRouter(
    prefix="/v1/tasks/{task_id}/demos", tags=["demos"], dependencies=[Depends(require_api_key)]
)


@router.post("", status_code=201)
async def upload_demo(task_id: str, request: Request, state: StateDep) -> dict[str, Any]:
    """Body: one episode as `application/msgpack` (openpi encoding) or `application/x-npz`."""
    state.store.get(task_id)  # 404 before reading a large body
    body = await read_body(request, state.settings.max_demo_bytes, "demo upload")
    demo, _prompt = parse_demo_body(
        body,
        request.headers.get("content-type", ""),
        state.settings.max_demo_steps,
        state.settings.max_image_side,
    )
    stored = await run_in_threadpool(state.store.add_demo, task_id, demo)
    state.refresh_gauges()
    return {
        "task_id": task_id,
        "demo_id": stored.demo_id,
        "steps": stored.steps,
        "created_at": stored.created_at,
    }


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
