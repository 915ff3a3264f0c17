"""The openpi websocket protocol on /infer and /: metadata frame, then obs -> result frames.

The transport knows nothing about models: it decodes, calls `answer`, encodes.
A bad observation gets a text frame naming the problem; the connection stays open.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from client.wire import packb
from server.auth import AUTH_DETAIL, key_is_valid
from server.errors import CLIENT_ERROR_TYPES, classify
from server.routers.infer import answer
from server.state import ServerState, get_ws_state

log = logging.getLogger("ricl.server")
router = APIRouter(tags=["websocket"])


async def _serve(websocket: WebSocket, state: ServerState, task: str | None) -> None:
    prev_total_ms: float | None = None
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        started = time.perf_counter()
        data = message.get("bytes")
        if data is None:
            state.metrics.errors.labels("text_frame").inc()
            await websocket.send_text("send observations as binary msgpack frames, not text")
            continue
        try:
            reply = await answer(state, data, task, "websocket")
        except CLIENT_ERROR_TYPES as exc:
            state.metrics.errors.labels(classify(exc)[1]).inc()
            await websocket.send_text(str(exc))
            continue
        except Exception:
            log.exception("websocket inference failed")
            state.metrics.errors.labels("internal").inc()
            await websocket.send_text("internal server error during inference; see server log")
            continue
        if prev_total_ms is not None:
            reply["server_timing"]["prev_total_ms"] = prev_total_ms
        await websocket.send_bytes(packb(reply))
        state.metrics.requests.labels("ws /infer", "ok").inc()
        prev_total_ms = 1e3 * (time.perf_counter() - started)


def over_connection_limit(websocket: WebSocket, state: ServerState) -> bool:
    # uvicorn's limit_concurrency refuses HTTP requests, never websocket upgrades.
    return getattr(websocket.app.state, "open_websockets", 0) >= state.settings.max_connections


async def _deny(
    websocket: WebSocket, state: ServerState, status: int, kind: str, detail: str
) -> None:
    state.metrics.errors.labels(kind).inc()
    await websocket.send_denial_response(JSONResponse({"detail": detail}, status))


async def handshake_refused(
    websocket: WebSocket, state: ServerState, key_ok: bool, task: str | None
) -> bool:
    """True once a refusal went out as plain HTTP: 401 bad key, 503 at the connection limit,
    404 unknown task."""
    if not key_ok:
        await _deny(websocket, state, 401, "auth", AUTH_DETAIL)
        return True
    if over_connection_limit(websocket, state):
        detail = (
            f"the server holds {state.settings.max_connections} websocket connections "
            "(RICL_MAX_CONNECTIONS); retry after a back-off"
        )
        await _deny(websocket, state, 503, "busy", detail)
        return True
    if task is not None:
        try:
            state.store.get(task)
        except CLIENT_ERROR_TYPES as exc:
            status, kind = classify(exc)
            await _deny(websocket, state, status, kind, str(exc))
            return True
    return False


@contextmanager
def counted(websocket: WebSocket) -> Iterator[None]:
    """Counted in the app's open websockets while inside; enter before any await, so that
    no two handshakes race past the limit."""
    app_state = websocket.app.state
    app_state.open_websockets = getattr(app_state, "open_websockets", 0) + 1
    try:
        yield
    finally:
        app_state.open_websockets -= 1


async def policy_socket(websocket: WebSocket, task: str | None = None) -> None:
    """Refusals happen at the handshake as plain HTTP (401 bad key, 404 unknown task,
    503 at the connection limit)."""
    state = get_ws_state(websocket)
    key_ok = key_is_valid(websocket.headers, state.api_keys)
    if await handshake_refused(websocket, state, key_ok, task):
        return
    with counted(websocket):
        await websocket.accept()
        state.metrics.connections.inc()
        try:
            await websocket.send_bytes(packb({**state.info(), "task": task}))
            await _serve(websocket, state, task)
        except WebSocketDisconnect:
            pass
        finally:
            state.metrics.connections.dec()


router.add_api_websocket_route("/infer", policy_socket)
router.add_api_websocket_route("/", policy_socket)
