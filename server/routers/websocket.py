"""The openpi websocket protocol on /infer and /: metadata frame, then obs -> result frames.

The transport knows nothing about models: it decodes, calls `answer`, encodes.
A bad observation gets a text frame naming the problem; the connection stays open.
"""

from __future__ import annotations

import logging
import time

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


def _over_connection_limit(websocket: WebSocket, state: ServerState) -> bool:
    # uvicorn's limit_concurrency refuses HTTP requests, never websocket upgrades.
    return getattr(websocket.app.state, "open_websockets", 0) >= state.settings.max_connections


async def policy_socket(websocket: WebSocket, task: str | None = None) -> None:
    """Refusals happen at the handshake as plain HTTP (401 bad key, 404 unknown task,
    503 at the connection limit)."""
    state = get_ws_state(websocket)
    if not key_is_valid(websocket.headers, state.api_keys):
        state.metrics.errors.labels("auth").inc()
        await websocket.send_denial_response(JSONResponse({"detail": AUTH_DETAIL}, 401))
        return
    if _over_connection_limit(websocket, state):
        state.metrics.errors.labels("busy").inc()
        detail = (
            f"the server holds {state.settings.max_connections} websocket connections "
            "(RICL_MAX_CONNECTIONS); retry after a back-off"
        )
        await websocket.send_denial_response(JSONResponse({"detail": detail}, 503))
        return
    if task is not None:
        try:
            state.store.get(task)
        except CLIENT_ERROR_TYPES as exc:
            status, kind = classify(exc)
            state.metrics.errors.labels(kind).inc()
            await websocket.send_denial_response(JSONResponse({"detail": str(exc)}, status))
            return
    app_state = websocket.app.state  # counted before any await: no race past the limit
    app_state.open_websockets = getattr(app_state, "open_websockets", 0) + 1
    try:
        await websocket.accept()
        state.metrics.connections.inc()
        try:
            await websocket.send_bytes(packb({**state.info(), "task": task}))
            await _serve(websocket, state, task)
        except WebSocketDisconnect:
            pass
        finally:
            state.metrics.connections.dec()
    finally:
        app_state.open_websockets -= 1


router.add_api_websocket_route("/infer", policy_socket)
router.add_api_websocket_route("/", policy_socket)
