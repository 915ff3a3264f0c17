"""A task's recent queries (server/query_log.py): as JSON, their top images, and a live feed.

The feed is a websocket of JSON text frames, `{"queries": [...]}` with every entry newer
than the last one sent (the log's entries first, or those after `?after=`). Besides the
`Authorization` header it takes the key as a subprotocol (server/auth.py), since a browser
can set no other header on a websocket.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, WebSocket
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from server.auth import chosen_subprotocol, require_api_key, websocket_key_is_valid
from server.images import IMAGE_RESPONSES, encode, image_response, media_type
from server.query_log import LoggedQuery
from server.routers.websocket import counted, handshake_refused
from server.state import ServerState, StateDep, get_ws_state

router = APIRouter(prefix="/v1/tasks/{task_id}/queries", tags=["queries"])
AfterQuery = Annotated[int, Query(ge=0, description="only queries with a larger query_id")]


def _log_key(state: ServerState, task_id: str) -> tuple[str, str]:
    """(task id, incarnation): the key of the task's current log; 404 for an unknown task."""
    return task_id, state.store.get(task_id).info.incarnation


@router.get("", dependencies=[Depends(require_api_key)])
async def list_queries(
    task_id: str,
    state: StateDep,
    after: AfterQuery = 0,
    limit: Annotated[int | None, Query(ge=1, le=1000, description="the newest this many")] = None,
) -> dict[str, Any]:
    """The task's last answered queries, oldest first (RICL_QUERY_LOG per task)."""
    log = state.query_log
    entries = log.entries(_log_key(state, task_id), after, limit)
    return {
        "task_id": task_id,
        "enabled": log.enabled,
        "capacity": log.per_task,
        "queries": [entry.to_json() for entry in entries],
    }


@router.get(
    "/{query_id}/top",
    dependencies=[Depends(require_api_key)],
    response_class=Response,
    responses=IMAGE_RESPONSES,
)
async def query_top_image(
    task_id: str,
    query_id: Annotated[int, Path(ge=1)],
    request: Request,
    state: StateDep,
) -> Response:
    """The query's top image as logged (subsampled to at most 128 px a side)."""
    kind = media_type(request.headers.get("accept"))
    entry = state.query_log.find(_log_key(state, task_id), query_id)
    if entry is None:
        raise HTTPException(
            404,
            f"query {query_id} of task {task_id!r} is not in the query log, which keeps the "
            f"last {state.query_log.per_task} queries of each task (RICL_QUERY_LOG); "
            f"GET /v1/tasks/{task_id}/queries lists them",
        )
    key = ("query", state.query_log.instance, query_id)
    image = entry.top_image

    def make() -> bytes:
        return encode(image, kind)

    return await run_in_threadpool(image_response, request, key, kind, state.image_cache, make)


async def query_feed(websocket: WebSocket, task_id: str, after: int = 0) -> None:
    """Refusals at the handshake, as on /infer: 401 bad key, 404 unknown task, 503 full."""
    state = get_ws_state(websocket)
    key_ok = websocket_key_is_valid(websocket, state.api_keys)
    if await handshake_refused(websocket, state, key_ok, task_id):
        return
    task = _log_key(state, task_id)
    with counted(websocket):
        await websocket.accept(subprotocol=chosen_subprotocol(websocket))
        closed = asyncio.create_task(_until_closed(websocket))
        try:
            await _send_new_entries(websocket, state, task, after, closed)
        finally:
            closed.cancel()


async def _send_new_entries(
    websocket: WebSocket,
    state: ServerState,
    task: tuple[str, str],
    after: int,
    closed: asyncio.Task[None],
) -> None:
    while True:
        waiting = asyncio.create_task(state.query_log.wait(task, after))
        await asyncio.wait({waiting, closed}, return_when=asyncio.FIRST_COMPLETED)
        if closed.done():
            waiting.cancel()
            return
        entries: list[LoggedQuery] = waiting.result()
        try:
            await websocket.send_json({"queries": [entry.to_json() for entry in entries]})
        except (WebSocketDisconnect, RuntimeError):  # closed while sending
            return
        after = entries[-1].query_id


async def _until_closed(websocket: WebSocket) -> None:
    """Reads (and ignores) what the client sends until it disconnects."""
    while (await websocket.receive())["type"] != "websocket.disconnect":
        pass


router.add_api_websocket_route("/feed", query_feed)
