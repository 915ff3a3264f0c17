"""Tasks: create/update, list, show, delete; and /v1/info."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from client.schema import MAX_PROMPT_CHARS
from retrieval_store.store import TaskBuffer, validate_task_id
from server.auth import require_api_key
from server.routers.body import read_json
from server.state import StateDep

router = APIRouter(prefix="/v1", tags=["tasks"], dependencies=[Depends(require_api_key)])


MAX_DESCRIPTION_CHARS = 10_000


class TaskSpec(BaseModel):
    prompt: str = Field(
        ...,
        min_length=1,
        max_length=MAX_PROMPT_CHARS,
        description="the instruction robots send, e.g. 'pick up the cube'",
    )
    description: str = Field("", max_length=MAX_DESCRIPTION_CHARS)


# What the schema needs: every character at its longest JSON escape (12 bytes: a
# surrogate pair, \ud83d\ude00), plus the keys and punctuation around them.
TASK_BODY_LIMIT = 12 * (MAX_PROMPT_CHARS + MAX_DESCRIPTION_CHARS) + 1024


def task_json(buffer: TaskBuffer) -> dict[str, Any]:
    return {
        "task_id": buffer.info.task_id,
        "prompt": buffer.info.prompt,
        "description": buffer.info.description,
        "created_at": buffer.info.created_at,
        "num_demos": len(buffer.demos),
        "num_steps": buffer.num_steps,
        "index": buffer.index.describe(),
    }


@router.get("/info")
def info(state: StateDep) -> dict[str, Any]:
    return state.info()


@router.put(
    "/tasks/{task_id}",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": TaskSpec.model_json_schema()}},
        }
    },
)
async def put_task(task_id: str, request: Request, state: StateDep) -> dict[str, Any]:
    """Body: JSON `{"prompt": ..., "description": ...}` (read after the API key is checked)."""
    validate_task_id(task_id)
    spec = await read_json(request, TaskSpec, TASK_BODY_LIMIT, "task JSON")
    buffer = await run_in_threadpool(state.store.put_task, task_id, spec.prompt, spec.description)
    return task_json(buffer)


@router.get("/tasks")
def list_tasks(state: StateDep) -> dict[str, Any]:
    return {"tasks": [task_json(b) for b in state.store.buffers()]}


@router.get("/tasks/{task_id}")
def get_task(task_id: str, state: StateDep) -> dict[str, Any]:
    return task_json(state.store.get(task_id))


@router.delete("/tasks/{task_id}")
def delete_task(task_id: str, state: StateDep) -> dict[str, Any]:
    state.store.delete_task(task_id)
    return {"deleted": task_id}
