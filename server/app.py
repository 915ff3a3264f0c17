"""The FastAPI app: `python -m server` (or `uvicorn server.app:app`). Reads like a table of
contents.

Importing this module is cheap and touches nothing on disk: the encoder, the policy and
the tasks are loaded when the app starts (its lifespan). `python -m server` (server/serve.py)
adds the limits only the HTTP server can enforce: header and idle deadlines, a connection
limit, the websocket frame size; plain `uvicorn server.app:app` warns that they are off.
The gRPC face (server/rpc/, RICL_GRPC_PORT) runs in the lifespan on the same event loop.
"""

from __future__ import annotations

import logging
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from server.errors import ERROR_RESPONSES, install_handlers
from server.guards import RequestGuard
from server.metrics import RequestMetrics
from server.routers import console, demos, frames, health, infer, queries, tasks, websocket
from server.rpc.server import GrpcFace
from server.settings import Settings, misnamed_key_warning
from server.state import VERSION, ServerState, build_state

log = logging.getLogger("ricl.server")
DEFAULT_BODY_TIMEOUT_S: float = Settings.model_fields["body_timeout_s"].default
UNGUARDED_WARNING = (
    "started without `python -m server`: no header or idle-connection deadline, no "
    "connection limit, and websocket frames are capped by uvicorn's --ws-max-size (16 MiB "
    "unless set) whatever RICL_MAX_MESSAGE_BYTES says; start it with `python -m server`"
)


def startup_warnings(settings: Settings, guarded_transport: bool) -> list[str]:
    warnings = [w for w in [misnamed_key_warning(os.environ)] if w]
    if not guarded_transport:
        warnings.append(UNGUARDED_WARNING)
    return warnings


async def start_grpc(settings: Settings, state: ServerState) -> GrpcFace | None:
    """The gRPC face on RICL_GRPC_HOST:RICL_GRPC_PORT, sharing ``state``; None when 0."""
    if not settings.grpc_port:
        return None
    face = GrpcFace(state)
    await face.start(settings.grpc_host, settings.grpc_port)
    return face


def create_app(settings: Settings | None = None, guarded_transport: bool = False) -> FastAPI:
    """`guarded_transport`: the app is served by server/serve.py's uvicorn config."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        resolved = settings or Settings()
        for warning in startup_warnings(resolved, guarded_transport):
            log.warning(warning)
        app.state.ricl = build_state(resolved)
        grpc_face = None
        try:
            grpc_face = await start_grpc(resolved, app.state.ricl)
            app.state.grpc_port = grpc_face.port if grpc_face else None
            yield
        finally:
            if grpc_face is not None:
                await grpc_face.stop()
            app.state.ricl.close()

    app = FastAPI(
        title="ricl-serve",
        version=VERSION,
        lifespan=lifespan,
        description="Policy server for a retrieval-augmented in-context-learning VLA",
        responses=ERROR_RESPONSES,
    )
    for module in (health, tasks, demos, frames, infer, queries, websocket, console):
        app.include_router(module.router)
    install_handlers(app)
    app.add_middleware(RequestMetrics)

    def body_timeout_s() -> float:
        state = getattr(app.state, "ricl", None)
        return state.settings.body_timeout_s if state is not None else DEFAULT_BODY_TIMEOUT_S

    # Outermost: dot segments are refused and the body deadline runs before anything else.
    app.add_middleware(RequestGuard, body_timeout_s=body_timeout_s)
    return app


app = create_app()
