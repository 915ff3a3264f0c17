"""WebsocketPolicy against a tiny in-thread websockets server speaking the openpi protocol."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import websockets.sync.server
from websockets.http11 import Response

from client import wire
from client.errors import ServerError, ServerUnreachable
from client.websocket_policy import WebsocketPolicy, websocket_url

METADATA = {"policy": "fake", "horizon": 15}


class FakeServer:
    """openpi frames: metadata, then obs -> {"actions", "echo_state"}; scripted misbehaviour.

    Observation keys steer it: ``bad`` -> a text frame; ``drop`` -> close the connection
    without answering (only on the first connection); ``hold`` -> answer only once the
    test sets ``release`` (at most 30 s: a failing test must not hang).
    """

    def __init__(self, api_key: str | None = None, max_size: int | None = None) -> None:
        self.api_key = api_key
        self.connections = 0
        self.headers: list = []  # websockets Headers (case-insensitive)
        self.paths: list[str] = []
        self.release = threading.Event()
        self._server = websockets.sync.server.serve(
            self._handle,
            "127.0.0.1",
            0,
            process_request=self._check_key,
            compression=None,
            max_size=max_size,
        )
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def _check_key(self, connection, request) -> Response | None:  # type: ignore[no-untyped-def]
        self.headers.append(request.headers)
        self.paths.append(request.path)
        if self.api_key and request.headers.get("Authorization") != f"Api-Key {self.api_key}":
            return connection.respond(403, "wrong API key\n")
        return None

    def _handle(self, connection: websockets.sync.server.ServerConnection) -> None:
        self.connections += 1
        number = self.connections
        connection.send(wire.packb(METADATA))
        for message in connection:
            obs = wire.unpackb(message)
            if "bad" in obs:
                connection.send("observation/state must have shape (8,), got (7,)")
                continue
            if "drop" in obs and number == 1:
                return  # closes the connection without a reply
            if "hold" in obs:
                self.release.wait(timeout=30)
            state = np.asarray(obs["observation/state"], dtype=np.float32)
            actions = np.tile(state, (15, 1))
            connection.send(wire.packb({"actions": actions, "connection": number}))

    def stop(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)


@pytest.fixture
def fake_server() -> Iterator[FakeServer]:
    server = FakeServer()
    yield server
    server.stop()


@pytest.fixture
def make_policy() -> Iterator[Callable[..., WebsocketPolicy]]:
    opened: list[WebsocketPolicy] = []

    def make(url: str, **kwargs) -> WebsocketPolicy:  # type: ignore[no-untyped-def]
        kwargs.setdefault("sleep", lambda _seconds: None)  # no backoff waits in tests
        policy = WebsocketPolicy(url, **kwargs)
        opened.append(policy)
        return policy

    yield make
    for policy in opened:
        policy.close()


def _obs(value: float = 0.25, **extra) -> dict:  # type: ignore[no-untyped-def]
    return {"observation/state": np.full(8, value, dtype=np.float32), **extra}


def test_url_forms() -> None:
    assert websocket_url("ws://h:8000/infer?task=a") == "ws://h:8000/infer?task=a"
    assert websocket_url("localhost", port=8000) == "ws://localhost:8000"
    assert websocket_url("http://h:8000") == "ws://h:8000"
    assert websocket_url("https://h") == "wss://h"
    assert websocket_url("ws://h:8000", task="stack-cubes") == "ws://h:8000/infer?task=stack-cubes"
    assert websocket_url("ws://h:8000/?x=1", task="t") == "ws://h:8000/?x=1&task=t"


def test_metadata_and_infer_round_trip(fake_server: FakeServer, make_policy) -> None:
    policy = make_policy(fake_server.url, task="stack-cubes")
    assert policy.metadata == METADATA
    assert policy.get_server_metadata() == METADATA
    result = policy.infer(_obs(0.5))
    assert result["actions"].shape == (15, 8)
    assert result["actions"].dtype == np.float32
    np.testing.assert_array_equal(result["actions"][3], np.full(8, 0.5, np.float32))
    assert policy.last_round_trip_ms is not None and policy.last_round_trip_ms > 0
    assert fake_server.paths == ["/infer?task=stack-cubes"]
    # openpi's handshake settings: no compression offered.
    assert "Sec-WebSocket-Extensions" not in fake_server.headers[0]


def test_api_key_header_sent_and_wrong_key_refused_without_retry() -> None:
    server = FakeServer(api_key="secret")
    try:
        with WebsocketPolicy(server.url, api_key="secret") as policy:
            assert policy.infer(_obs())["actions"].shape == (15, 8)
        assert server.headers[0]["Authorization"] == "Api-Key secret"
        before = len(server.headers)
        with pytest.raises(ServerError, match="API key") as refused:
            WebsocketPolicy(server.url, api_key="wrong", connect_retries=3)
        assert refused.value.status == 403
        assert len(server.headers) == before + 1  # a refusal is not retried
    finally:
        server.stop()


def test_text_frame_raises_server_error_and_connection_stays_usable(
    fake_server: FakeServer, make_policy
) -> None:
    policy = make_policy(fake_server.url)
    with pytest.raises(ServerError, match=r"must have shape \(8,\)") as error:
        policy.infer(_obs(bad=True))
    assert isinstance(error.value, RuntimeError)  # what openpi-client users catch
    assert error.value.status is None
    assert policy.infer(_obs(0.1))["connection"] == 1
    assert policy.reconnects == 0


def test_dropped_connection_is_reopened_and_observation_resent(
    fake_server: FakeServer, make_policy
) -> None:
    policy = make_policy(fake_server.url)
    result = policy.infer(_obs(0.3, drop=True))
    assert result["connection"] == 2
    np.testing.assert_allclose(result["actions"][0], 0.3)
    assert policy.reconnects == 1
    assert policy.metadata == METADATA


def test_receive_timeout_raises_then_next_infer_reconnects(
    fake_server: FakeServer, make_policy
) -> None:
    policy = make_policy(fake_server.url)
    policy.timeout_s = 0.2  # the server holds this reply until the test releases it
    with pytest.raises(TimeoutError, match="no reply"):
        policy.infer(_obs(hold=True))
    policy.timeout_s = 30  # the reconnect and the next reply: generous, only against a hang
    fake_server.release.set()  # the late reply goes to the closed first connection
    # The late reply to the held request must not be taken as the answer to this one.
    result = policy.infer(_obs(0.7))
    np.testing.assert_allclose(result["actions"][0], 0.7)
    assert result["connection"] == 2


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_unreachable_server_raises_after_bounded_retries() -> None:
    url = f"ws://127.0.0.1:{_free_port()}"
    sleeps: list[float] = []
    with pytest.raises(ServerUnreachable, match="after 3 attempts"):
        WebsocketPolicy(url, connect_retries=2, retry_backoff_s=0.05, sleep=sleeps.append)
    assert sleeps == [0.05, 0.1]  # bounded, doubling: not forever


def test_backoff_doubles_up_to_five_seconds() -> None:
    sleeps: list[float] = []
    with pytest.raises(ServerUnreachable, match="after 6 attempts"):
        WebsocketPolicy(
            f"ws://127.0.0.1:{_free_port()}",
            connect_retries=5,
            retry_backoff_s=1,
            sleep=sleeps.append,
        )
    assert sleeps == [1, 2, 4, 5, 5]


def test_server_going_away_for_good_raises_connection_error(make_policy) -> None:
    server = FakeServer()
    policy = make_policy(server.url, connect_retries=1)
    server.stop()
    with pytest.raises(ConnectionError):
        policy.infer(_obs())


def test_unencodable_observation_fails_before_sending(fake_server: FakeServer, make_policy) -> None:
    policy = make_policy(fake_server.url)
    with pytest.raises(TypeError):
        policy.infer({"observation/state": object()})
    assert policy.infer(_obs())["connection"] == 1


def test_close_is_idempotent_and_context_manager_closes(fake_server: FakeServer) -> None:
    with WebsocketPolicy(fake_server.url) as policy:
        policy.reset()
    policy.close()
    assert policy._conn is None


def test_oversized_observation_is_a_clear_error_not_a_retry_loop() -> None:
    server = FakeServer(max_size=1000)
    try:
        with WebsocketPolicy(server.url, sleep=lambda _seconds: None) as policy:
            with pytest.raises(ServerError, match="too large"):
                policy.infer(_obs(image=np.zeros((64, 64, 3), np.uint8)))
            assert server.connections == 1
            assert policy.infer(_obs(0.2))["connection"] == 2  # next call reconnects
    finally:
        server.stop()
