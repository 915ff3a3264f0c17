"""A policy that runs on a ricl-serve server over its typed gRPC face (ricl.v1), with the
interface of ``WebsocketPolicy``: ``infer(obs) -> result``, ``reset()``, ``close()``.

    with GrpcPolicy("grpc://127.0.0.1:50051", task="stack-cubes") as policy:
        result = policy.infer(obs)          # result["actions"]: (15, 8) float32

The observation dict and the result dict are the websocket's (client.protowire converts);
``ChunkExecutor`` and ``sim_client.run --server grpc://HOST:PORT`` take it as they take
``WebsocketPolicy``. By default a robot's session is one ``InferStream`` stream; a refusal
ends the stream (the next ``infer`` opens another), ``streaming=False`` uses unary ``Infer``.
Every observation first gets the server's own check with the limits ``Info`` reports: a bad
one raises ``ObservationRefused`` and nothing is sent. A server that went away is reached
again (bounded retries with exponential backoff) and the observation sent once more.
grpcio and numpy only; no pickle anywhere.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

import grpc

from client import protowire
from client.contract import ObservationError, detect_style
from client.errors import ServerError, ServerUnreachable
from client.precheck import ObservationRefused, observation_refusal, reported_limit
from client.remote import RemotePolicy, Retries, check_connection_options
from client.rpc import ricl_pb2 as pb
from client.rpc import ricl_pb2_grpc

logger = logging.getLogger(__name__)

SCHEME = "grpc://"
DEFAULT_PORT = 50051
_RETRIED = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


class GrpcServerError(ServerError):
    """The server refused a call; ``code`` is its gRPC status (INVALID_ARGUMENT, ...)."""

    def __init__(self, detail: str, code: grpc.StatusCode, *, context: str = "") -> None:
        self.code = code
        super().__init__(detail, context=f"{context} [{code.name}]")


def grpc_target(url: str, port: int | None = None) -> str:
    """``host:port`` for ``grpc://host:port``, ``host:port`` or a bare host (port 50051)."""
    target = url[len(SCHEME) :] if url.startswith(SCHEME) else url
    target = target.rstrip("/")
    if port is not None:
        return f"{target}:{port}"
    return target if ":" in target else f"{target}:{DEFAULT_PORT}"


def channel_options(max_message_bytes: int = -1) -> list[tuple[str, int]]:
    return [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", -1),
    ]


def auth_metadata(api_key: str | None) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Api-Key {api_key}"),) if api_key else ()


def server_error(exc: grpc.RpcError, context: str) -> ServerError | ServerUnreachable:
    """A failed call as the error every client tool raises."""
    code, detail = exc.code(), exc.details() or ""
    if code is grpc.StatusCode.UNAVAILABLE:
        return ServerUnreachable(f"{context}: {detail}. Is the server running on that port?")
    return GrpcServerError(detail, code, context=context)


class _StreamChannel:
    """The policy's grpc.aio side: a private event loop and one channel on it, kept for the
    policy's life, so a new stream (after a refusal or a timeout) reuses the connection."""

    def __init__(self, target: str) -> None:
        self.loop = asyncio.new_event_loop()
        self.channel = self.loop.run_until_complete(_open_channel(target))

    def close(self) -> None:
        self.loop.run_until_complete(self.channel.close())
        self.loop.close()


class _Session:
    """One InferStream, driven on the stream channel's loop by the caller's thread: it
    writes the observation and reads the reply itself. The sync API would hand each
    request to a thread that consumes the request iterator; without that hop (and with each
    observation serialised once) the stream's overhead above the websocket's fell from 1.0
    to 0.5 ms a round (docs/benchmarks/bench_transports.txt). A reply later than
    ``timeout_s`` raises ``TimeoutError``."""

    def __init__(self, stream: _StreamChannel, metadata: tuple, timeout_s: float) -> None:
        self._loop = stream.loop
        self._timeout_s = timeout_s
        self._call = self._loop.run_until_complete(_open_stream(stream.channel, metadata))

    def exchange(self, message: bytes) -> pb.ActionChunk:
        reply = self._loop.run_until_complete(self._round(message))
        if reply is grpc.aio.EOF:
            raise EOFError("the server ended the stream")
        return reply

    async def _round(self, message: bytes) -> Any:
        async with asyncio.timeout(self._timeout_s):  # no task of its own, as wait_for makes
            await self._call.write(message)
            return await self._call.read()

    def close(self) -> None:
        self._call.cancel()


async def _open_channel(target: str) -> grpc.aio.Channel:
    """Made on the loop that will drive it, as grpc.aio needs."""
    return grpc.aio.insecure_channel(target, options=channel_options())


async def _open_stream(channel: grpc.aio.Channel, metadata: tuple) -> Any:
    stream = channel.stream_stream(
        method_path("InferStream"), response_deserializer=pb.ActionChunk.FromString
    )  # takes serialized Observations
    return stream(metadata=metadata)


def method_path(method: str) -> str:
    """``/ricl.v1.Policy/<method>``, as the generated stub calls it."""
    return f"/{pb.DESCRIPTOR.services_by_name['Policy'].full_name}/{method}"


class GrpcPolicy(RemotePolicy):
    """openpi-style policy client over gRPC.

    Args:
        url: ``grpc://host:port``, ``host:port`` or a bare host (port 50051).
        api_key: sent as ``authorization: Api-Key <key>`` metadata on every call.
        timeout_s: longest wait for the server's Info or one reply.
        connect_retries: extra attempts to reach the server after the first fails.
        retry_backoff_s: wait before the first retry; doubles each retry (at most 5 s).
        port: appended to ``url`` (as ``WebsocketPolicy`` takes it).
        task: the task to run, sent with every observation that names none.
        streaming: one InferStream for the session (default) or unary Infer calls.
        sleep: waits out the retry backoff (``time.sleep``; tests pass a recorder).
    """

    def __init__(
        self,
        url: str = f"{SCHEME}127.0.0.1:{DEFAULT_PORT}",
        api_key: str | None = None,
        timeout_s: float = 30,
        connect_retries: int = 5,
        *,
        retry_backoff_s: float = 0.5,
        port: int | None = None,
        task: str | None = None,
        streaming: bool = True,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        check_connection_options(timeout_s, connect_retries)
        self.url = SCHEME + grpc_target(url, port)
        self.task = task
        self.streaming = streaming
        self.timeout_s = float(timeout_s)
        self.connect_retries = connect_retries
        self.retry_backoff_s = retry_backoff_s
        self._retries = Retries(connect_retries, retry_backoff_s, sleep)
        self._metadata = auth_metadata(api_key)
        self._target = grpc_target(url, port)
        self._channel = grpc.insecure_channel(self._target, options=channel_options())
        self._stub = ricl_pb2_grpc.PolicyStub(self._channel)
        self._infer = self._channel.unary_unary(
            method_path("Infer"), response_deserializer=pb.ActionChunk.FromString
        )  # takes the serialized Observation
        self._stream_channel: _StreamChannel | None = None  # made with the first stream
        self._session: _Session | None = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0  # times the server was reached again after it went away
        self.last_round_trip_ms: float | None = None  # send to reply of the last infer()
        self._connect()

    # -- the policy interface -------------------------------------------------------------

    def infer(self, obs: dict) -> dict:
        """Send one observation, return the server's result (``actions``, ``server_timing``...).

        Raises ``ObservationRefused`` (nothing sent) for one ricl-serve would refuse,
        ``GrpcServerError`` for a refusal by the server.
        """
        # serialised once (encoding errors are the caller's): its size is checked, then it is sent
        message, sent = protowire.serialized_observation(obs, default_task=self.task or "")
        refusal = self._refusal(message, sent)
        if refusal is not None:
            raise ObservationRefused(refusal, self.url)
        start = time.perf_counter()
        try:
            reply = self._exchange(message)
        except ServerUnreachable:
            logger.warning("%s went away; reaching it again", self.url)
            self._reconnect()
            reply = self._exchange(message)
        self.last_round_trip_ms = (time.perf_counter() - start) * 1e3
        return protowire.reply_dict(reply, style=_style(obs))

    def close(self) -> None:
        """End the stream and close the channels (idempotent)."""
        self._drop()
        if self._stream_channel is not None:
            stream_channel, self._stream_channel = self._stream_channel, None
            stream_channel.close()
        self._channel.close()

    # -- calls ----------------------------------------------------------------------------

    def _refusal(self, message: bytes, sent: dict[str, Any]) -> str | None:
        limit = reported_limit(self.metadata, "max_message_bytes")
        if limit is not None and len(message) > limit:
            return f"message is {len(message)} bytes; the limit is {limit}"
        return observation_refusal(sent, self.metadata)

    def _exchange(self, message: bytes) -> pb.ActionChunk:
        context = f"inference at {self.url}"
        try:
            if not self.streaming:
                return self._infer(message, timeout=self.timeout_s, metadata=self._metadata)
            if self._session is None:
                if self._stream_channel is None:
                    self._stream_channel = _StreamChannel(self._target)
                self._session = _Session(self._stream_channel, self._metadata, self.timeout_s)
            return self._session.exchange(message)
        except grpc.RpcError as exc:
            self._drop()
            if exc.code() is grpc.StatusCode.DEADLINE_EXCEEDED:
                raise self._timeout() from None
            raise server_error(exc, context) from exc
        except TimeoutError:
            self._drop()  # a late reply would answer the next observation: start afresh
            raise self._timeout() from None
        except EOFError as exc:
            self._drop()
            raise ServerUnreachable(f"{context}: {exc}", connected=True) from exc

    def _timeout(self) -> TimeoutError:
        return TimeoutError(
            f"no reply from {self.url} within {self.timeout_s:g} s; the stream was closed and "
            "the next infer() opens another (raise timeout_s if the model is slow)"
        )

    def _reconnect(self) -> None:
        self._drop()
        self.reconnects += 1
        self._connect()

    def _connect(self) -> None:
        def refused(exc: Exception) -> Exception | None:
            code = exc.code() if isinstance(exc, grpc.RpcError) else None
            return None if code in _RETRIED else server_error(exc, f"connecting to {self.url}")

        self.metadata = self._retries.connect(
            self._info,
            (grpc.RpcError,),
            refused,
            self.url,
            "Is the server running with RICL_GRPC_PORT, and is the URL right?",
        )

    def _info(self) -> dict[str, Any]:
        info = self._stub.Info(pb.InfoRequest(), timeout=self.timeout_s, metadata=self._metadata)
        return info_dict(info)

    def _drop(self) -> None:
        if self._session is not None:
            session, self._session = self._session, None
            session.close()


def info_dict(info: pb.ServerInfo) -> dict[str, Any]:
    """ServerInfo as /v1/info's dict; the typed fields keep their integers (a Struct holds
    only floats)."""
    typed = protowire.message_dict(info)
    return {**typed.pop("metadata"), **typed}


def _style(obs: dict) -> str | None:
    try:
        return detect_style(obs)
    except ObservationError:  # the server accepted it anyway: no RICL keys, no query_actions
        return None
