"""A policy that runs on a ricl-serve (or any openpi) server, over the openpi websocket protocol.

    with WebsocketPolicy("ws://127.0.0.1:8000/infer?task=stack-cubes") as policy:
        result = policy.infer(obs)          # result["actions"]: (15, 8) float32

Frames: on connect the server sends msgpack(metadata); then each binary
msgpack(observation) gets one binary msgpack(result) back. A text frame is the
server naming what is wrong with the observation: raised as ``ServerError``.
Against ricl-serve (its metadata says so) every observation first gets the server's own
check (client.contract, with the limits from the metadata frame): a bad one raises
``ObservationRefused``, a ``ServerError`` whose ``detail`` is the message the server
would send, and nothing is sent.
A dropped connection is reopened (bounded retries with exponential backoff) and
the observation sent again once. Decoded arrays are read-only: copy to modify.
"""

from __future__ import annotations

import logging
import time
import urllib.parse
from collections.abc import Callable
from typing import Any

import websockets.exceptions
import websockets.sync.client

from client import wire
from client.errors import ServerError, ServerUnreachable
from client.precheck import RICL_SERVE, ObservationRefused, observation_refusal, reported_limit
from client.remote import RemotePolicy, Retries, check_connection_options

logger = logging.getLogger(__name__)

_NO_RETRY_STATUSES = {400, 401, 403, 404}
_CLOSE_MESSAGE_TOO_BIG = 1009

__all__ = ["ObservationRefused", "WebsocketPolicy", "check_message", "websocket_url"]


def check_message(message: bytes, metadata: dict[str, Any]) -> str | None:
    """What a ricl-serve server would answer about ``message`` as a text frame (the
    checks of its ``answer``, with the limits from its metadata frame), or None when it
    accepts it or the server is not ricl-serve (other openpi servers take other keys)."""
    if metadata.get("server") != RICL_SERVE:
        return None
    try:
        obs = wire.unpackb(message, max_bytes=reported_limit(metadata, "max_message_bytes"))
    except wire.WireError as exc:
        return str(exc)
    return observation_refusal(obs, metadata)


def websocket_url(url: str, port: int | None = None, task: str | None = None) -> str:
    """The ws:// URL for ``url``, which may be ws(s)://..., http(s)://... or a bare host.

    ``port`` is appended as openpi-client does; ``task`` adds ``?task=<id>``.
    """
    if url.startswith(("http://", "https://")):
        url = "ws" + url[len("http") :]
    elif not url.startswith(("ws://", "wss://")):
        url = f"ws://{url}"
    if port is not None:
        url += f":{port}"
    if task is not None:
        separator = "&" if urllib.parse.urlsplit(url).query else "?"
        if not urllib.parse.urlsplit(url).path and separator == "?":
            url += "/infer"
        url += f"{separator}task={urllib.parse.quote(task, safe='')}"
    return url


class WebsocketPolicy(RemotePolicy):
    """openpi-compatible policy client: ``infer(obs) -> result``, ``reset()``, ``close()``.

    Args:
        url: ``ws://host:port/infer?task=<id>``, ``ws://host:port`` or a bare ``host``.
        api_key: sent as ``Authorization: Api-Key <key>`` at the handshake.
        timeout_s: longest wait for the connection, the metadata frame or one reply.
        connect_retries: extra connection attempts after the first fails.
        retry_backoff_s: wait before the first retry; doubles each retry (at most 5 s).
        port: appended to ``url`` (as openpi's ``WebsocketClientPolicy(host, port)``).
        task: the task to run (adds ``?task=<id>`` to the URL).
        sleep: waits out the retry backoff (``time.sleep``; tests pass a recorder).
    """

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8000",
        api_key: str | None = None,
        timeout_s: float = 30,
        connect_retries: int = 5,
        *,
        retry_backoff_s: float = 0.5,
        port: int | None = None,
        task: str | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        check_connection_options(timeout_s, connect_retries)
        self.url = websocket_url(url, port=port, task=task)
        self.timeout_s = float(timeout_s)
        self.connect_retries = connect_retries
        self.retry_backoff_s = retry_backoff_s
        self._retries = Retries(connect_retries, retry_backoff_s, sleep)
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._conn: websockets.sync.client.ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0  # connections reopened after a drop or a timeout
        self.last_round_trip_ms: float | None = None  # send to reply of the last infer()
        self._connect()

    # -- the policy interface -------------------------------------------------------------

    def infer(self, obs: dict) -> dict:
        """Send one observation, return the server's result (``actions``, ``server_timing``...).

        Raises ``ObservationRefused`` (nothing sent) for one ricl-serve would refuse.
        """
        message = wire.packb(obs)  # encoding errors are the caller's, before any I/O
        refusal = check_message(message, self.metadata)
        if refusal is not None:
            raise ObservationRefused(refusal, self.url)
        start = time.perf_counter()
        try:
            reply = self._exchange(message)
        except websockets.exceptions.ConnectionClosed as exc:
            self._raise_if_refused(exc)
            logger.warning("connection to %s dropped (%s); reconnecting", self.url, exc)
            self._reconnect()
            try:
                reply = self._exchange(message)
            except websockets.exceptions.ConnectionClosed as again:
                self._drop()
                self._raise_if_refused(again)
                raise ServerUnreachable(
                    f"connection to {self.url} dropped again right after reconnecting: {again}"
                ) from again
        self.last_round_trip_ms = (time.perf_counter() - start) * 1e3
        if isinstance(reply, str):
            raise ServerError(reply, context=f"inference at {self.url}")
        return wire.unpackb(reply)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        self._drop()

    # -- connection handling --------------------------------------------------------------

    def _exchange(self, message: bytes) -> str | bytes:
        if self._conn is None:
            self._reconnect()
        assert self._conn is not None
        self._conn.send(message)
        try:
            return self._conn.recv(timeout=self.timeout_s)
        except TimeoutError:
            # A late reply would be read as the answer to the next observation: start afresh.
            self._drop()
            raise TimeoutError(
                f"no reply from {self.url} within {self.timeout_s:g} s; the connection was "
                "closed and the next infer() reconnects (raise timeout_s if the model is slow)"
            ) from None

    def _reconnect(self) -> None:
        self._drop()
        self.reconnects += 1
        self._connect()

    def _connect(self) -> None:
        def refused(exc: Exception) -> Exception | None:
            if isinstance(exc, websockets.exceptions.InvalidStatus):
                status = exc.response.status_code
                if status in _NO_RETRY_STATUSES:
                    return _handshake_error(self.url, status, exc)
            return None

        self._conn, self.metadata = self._retries.connect(
            self._open,
            (OSError, TimeoutError, websockets.exceptions.WebSocketException),
            refused,
            self.url,
            "Is the server running, and is the URL right?",
        )

    def _open(self) -> tuple[websockets.sync.client.ClientConnection, dict[str, Any]]:
        conn = websockets.sync.client.connect(
            self.url,
            compression=None,
            max_size=None,
            additional_headers=self._headers,
            open_timeout=self.timeout_s,
        )
        # Held open across calls and closed in _drop(); entering it is what websockets >= 17.1
        # asks of a connection used outside a `with` block (and is a no-op before that).
        conn.__enter__()
        try:
            first = conn.recv(timeout=self.timeout_s)
        except BaseException:
            conn.close()
            raise
        if isinstance(first, str):
            conn.close()
            raise ServerError(first, context=f"connecting to {self.url}")
        metadata = wire.unpackb(first)
        if not isinstance(metadata, dict):
            conn.close()
            raise ServerError(
                f"the first frame should be a metadata map, got {type(metadata).__name__}",
                context=f"connecting to {self.url}",
            )
        return conn, metadata

    def _drop(self) -> None:
        if self._conn is not None:
            conn, self._conn = self._conn, None
            conn.close()

    def _raise_if_refused(self, exc: websockets.exceptions.ConnectionClosed) -> None:
        if exc.rcvd is not None and exc.rcvd.code == _CLOSE_MESSAGE_TOO_BIG:
            self._drop()
            raise ServerError(
                f"the server refused the observation as too large (close code 1009: "
                f"{exc.rcvd.reason or 'message too big'}); send smaller images (224x224 is enough)",
                context=f"inference at {self.url}",
            ) from exc


def _handshake_error(url: str, status: int, exc: Exception) -> ServerError:
    hints = {
        401: "the server needs an API key: pass api_key= (the ricl CLI and sim_client "
        "read it from RICL_API_KEY)",
        403: "the server refused the connection",
        404: "unknown task (see `ricl tasks`) or no websocket at this path: use "
        "ws://host:port/infer?task=<id> or ws://host:port/",
        400: "the server refused the handshake",
    }
    body = exc.response.body.decode("utf-8", "replace").strip() if exc.response.body else ""
    detail = hints[status] + (f" ({body})" if body else "")
    return ServerError(detail, status, context=f"connecting to {url}")
