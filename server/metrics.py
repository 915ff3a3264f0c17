"""Prometheus metrics, one registry per app (so several apps can live in one process)."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)
# Label values come from these fixed sets only: a client-chosen string as a label would
# add a time series per distinct value (memory without bound).
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
UNMATCHED_ROUTE = "unmatched"


def method_label(method: str) -> str:
    return method if method in HTTP_METHODS else "other"


def route_label(route: object) -> str:
    """The matched route's template (`/v1/tasks/{task_id}`), never the request's path."""
    path = getattr(route, "path", None)
    return path if isinstance(path, str) else UNMATCHED_ROUTE


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "ricl_requests", "Requests handled", ["route", "status"], registry=self.registry
        )
        self.errors = Counter(
            "ricl_errors", "Requests refused or failed, by kind", ["kind"], registry=self.registry
        )
        self.infer_seconds = Histogram(
            "ricl_infer_seconds",
            "Server-side inference time",
            ["transport"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.retrieval_seconds = Histogram(
            "ricl_retrieval_seconds",
            "k-NN query time",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.request_seconds = Histogram(
            "ricl_request_seconds",
            "REST request time",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "ricl_batch_size",
            "Queries per batched forward pass",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32),
            registry=self.registry,
        )
        self.tasks = Gauge("ricl_tasks", "Tasks held", registry=self.registry)
        self.demos = Gauge("ricl_demos", "Demos held, all tasks", registry=self.registry)
        self.connections = Gauge(
            "ricl_websocket_connections", "Open websocket connections", registry=self.registry
        )
        self.queued = Gauge(
            "ricl_queue_depth", "Queries waiting for an inference worker", registry=self.registry
        )
        self.batches_running = Gauge(
            "ricl_batches_running", "Batches in inference workers now", registry=self.registry
        )


class RequestMetrics:
    """Pure ASGI middleware counting HTTP requests by method, route template and status.

    Pure ASGI, not BaseHTTPMiddleware: that one reads `receive` in a task group, which
    turns an HTTPException raised while reading the body (a 408) into an ExceptionGroup.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500  # unless a response starts: an unhandled error becomes a 500 outside

        async def send_and_note(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            state = getattr(scope["app"].state, "ricl", None)
            if state is not None:
                route = route_label(scope.get("route"))
                label = f"{method_label(scope['method'])} {route}"
                state.metrics.requests.labels(label, str(status)).inc()
                state.metrics.request_seconds.labels(route).observe(time.perf_counter() - started)
