"""Inference over plain HTTP: msgpack observation in, msgpack result out."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from client.wire import packb, unpackb
from server.adapters import parse_observation
from server.auth import require_api_key
from server.routers.body import read_body
from server.state import ServerState, StateDep

router = APIRouter(prefix="/v1", tags=["infer"], dependencies=[Depends(require_api_key)])


async def answer(
    state: ServerState, message: bytes, task: str | None, transport: str
) -> dict[str, Any]:
    """Decode, validate and infer one observation message (shared with the websocket)."""
    payload = unpackb(message, max_bytes=state.settings.max_message_bytes)
    return await infer_payload(state, payload, task, transport)


async def infer_payload(
    state: ServerState, payload: Any, task: str | None, transport: str
) -> dict[str, Any]:
    """Validate and infer one decoded observation (shared with gRPC)."""
    obs = parse_observation(payload, state.settings.max_image_side)
    return await state.engine.infer(obs, task, transport)


@router.post(
    "/tasks/{task_id}/infer",
    response_class=Response,
    responses={200: {"content": {"application/msgpack": {}}}},
)
async def infer(task_id: str, request: Request, state: StateDep) -> Response:
    """Body: one observation (openpi msgpack). Reply: msgpack with `actions` (H, 8)."""
    state.store.get(task_id)
    body = await read_body(request, state.settings.max_message_bytes, "observation")
    reply = await answer(state, body, task_id, "http")
    return Response(packb(reply), media_type="application/msgpack")
