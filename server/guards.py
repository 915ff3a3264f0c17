"""ASGI guards in front of every route: dot segments refused, a deadline on request bodies.

uvicorn bounds headers and idle connections (see server/serve.py) but not how long a
client may take to send a body: `RequestGuard` gives the whole body one deadline
(RICL_BODY_TIMEOUT_S) and answers 408 after it. A response sent before the body was
read (401, 404, 413) closes the connection, so a client trickling a body it was
already refused cannot keep the connection busy.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

DOT_SEGMENTS = frozenset({".", ".."})
CLOSE = (b"connection", b"close")


def dot_segment(path: str) -> str | None:
    """The first '.' or '..' segment of the (percent-decoded) path, else None.

    A proxy or client that resolves dot segments would send the request to another
    route (`/v1/tasks/T/demos/..` is `DELETE /v1/tasks/T`); the server never does.
    """
    return next((s for s in path.split("/") if s in DOT_SEGMENTS), None)


def _has_body(scope: Scope) -> bool:
    for name, value in scope["headers"]:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() != b"0"):
            return True
    return False


class BodyTimeout(HTTPException):
    def __init__(self, timeout_s: float) -> None:
        super().__init__(
            408,
            f"the request body did not arrive within {timeout_s:g} s (RICL_BODY_TIMEOUT_S); "
            "send it faster, or raise the limit on the server for big uploads on slow links",
            headers={"Connection": "close"},
        )


class _BodyWatch:
    """The request's `receive` under one deadline; `send` that closes on an unread body."""

    def __init__(self, scope: Scope, receive: Receive, send: Send, timeout_s: float) -> None:
        self._receive = receive
        self._send = send
        self._timeout_s = timeout_s
        self._deadline = asyncio.get_running_loop().time() + timeout_s
        self._body_done = not _has_body(scope)

    async def receive(self) -> Message:
        if self._body_done:  # what follows the body is the disconnect: no deadline
            return await self._receive()
        remaining = self._deadline - asyncio.get_running_loop().time()
        try:
            async with asyncio.timeout(max(remaining, 0)):
                message = await self._receive()
        except TimeoutError:
            raise BodyTimeout(self._timeout_s) from None
        if message["type"] != "http.request" or not message.get("more_body", False):
            self._body_done = True
        return message

    async def send(self, message: Message) -> None:
        if message["type"] == "http.response.start" and not self._body_done:
            message = {**message, "headers": [*message.get("headers", []), CLOSE]}
        await self._send(message)


class RequestGuard:
    """Pure ASGI middleware (no buffering); `body_timeout_s` is read per request."""

    def __init__(self, app: ASGIApp, body_timeout_s: Callable[[], float]) -> None:
        self.app = app
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        segment = dot_segment(scope["path"])  # servers give the path percent-decoded
        if segment is not None:
            await self._refuse_dot_segment(scope, send, segment)
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        watch = _BodyWatch(scope, receive, send, self.body_timeout_s())
        await self.app(scope, watch.receive, watch.send)

    @staticmethod
    async def _refuse_dot_segment(scope: Scope, send: Send, segment: str) -> None:
        if scope["type"] == "websocket":  # closing before accept: the handshake gets 403
            await send({"type": "websocket.close", "code": 1008})
            return
        detail = (
            f"the path {scope['path']!r} has a {segment!r} segment; the server does not "
            "resolve dot segments: name the resource directly (ids are never '.' or '..')"
        )
        headers = [(b"content-type", b"application/json")]
        if _has_body(scope):
            headers.append(CLOSE)
        await send({"type": "http.response.start", "status": 400, "headers": headers})
        await send({"type": "http.response.body", "body": json.dumps({"detail": detail}).encode()})
