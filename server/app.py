"""The FastAPI app: `uvicorn server.app:app`. Reads like a table of contents.

Importing this module is cheap and touches nothing on disk: the encoder, the
policy and the tasks are loaded when the app starts (its lifespan).
"""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request

from server.errors import ERROR_RESPONSES, install_handlers
from server.routers import demos, health, infer, tasks, websocket
from server.settings import Settings
from server.state import VERSION, build_state


def create_app(settings: Settings | None = None) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        app.state.ricl = build_state(settings or Settings())
        yield
        app.state.ricl.close()

    app = FastAPI(
        title="ricl-serve",
        version=VERSION,
        lifespan=lifespan,
        description="Policy server for a retrieval-augmented in-context-learning VLA",
        responses=ERROR_RESPONSES,
    )
    for module in (health, tasks, demos, infer, websocket):
        app.include_router(module.router)
    install_handlers(app)

    @app.middleware("http")
    async def count_requests(request: Request, call_next):  # type: ignore[no-untyped-def]
        started = time.perf_counter()
        status = 500  # unless call_next returns: an unhandled error becomes a 500 outside
        try:
            response = await call_next(request)
            status = response.status_code
            return response
        finally:
            route = getattr(request.scope.get("route"), "path", "unmatched")
            state = getattr(request.app.state, "ricl", None)
            if state is not None:
                state.metrics.requests.labels(f"{request.method} {route}", str(status)).inc()
                state.metrics.request_seconds.labels(route).observe(time.perf_counter() - started)

    return app


app = create_app()
