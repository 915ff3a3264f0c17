"""Liveness and metrics. /healthz is open even with API keys, so load balancers can probe it."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from server.auth import require_api_key
from server.state import StateDep

router = APIRouter(tags=["health"])


@router.get("/healthz", response_class=PlainTextResponse)
def healthz() -> str:
    return "OK\n"


@router.get(
    "/metrics",
    dependencies=[Depends(require_api_key)],
    response_class=PlainTextResponse,  # documents text/plain (Prometheus text format)
)
def metrics(state: StateDep) -> Response:
    state.refresh_gauges()
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
