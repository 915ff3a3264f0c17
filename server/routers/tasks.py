"""Tasks: create/update, list, show, delete; and /v1/info."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from retrieval_store.store import TaskBuffer
from server.auth import require_api_key
from server.state import StateDep

router = APIRouter(prefix="/v1", tags=["tasks"], dependencies=[Depends(require_api_key)])


class TaskSpec(BaseModel):
    prompt: str = Field(
        ...,
        min_length=1,
        max_length=1000,
        description="the instruction robots send, e.g. 'pick up the cube'",
    )
    description: str = Field("", max_length=10_000)


def task_json(buffer: TaskBuffer) -> dict[str, Any]:
    return {
        "task_id": buffer.info.task_id,
        "prompt": buffer.info.prompt,
        "description": buffer.info.description,
        "created_at": buffer.info.created_at,
        "num_demos": len(buffer.demos),
        "num_steps": buffer.num_steps,
        "index": {"type": "IndexFlatL2", "dim": buffer.index.dim, "rows": len(buffer.index)},
    }


@router.get("/info")
def info(state: StateDep) -> dict[str, Any]:
    return state.info()


@router.put("/tasks/{task_id}")
def put_task(task_id: str, spec: TaskSpec, state: StateDep) -> dict[str, Any]:
    buffer = state.store.put_task(task_id, spec.prompt, spec.description)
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
