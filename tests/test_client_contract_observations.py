"""One contract for observations: WebsocketPolicy refuses on the robot, before sending,
exactly the observations the server refuses, with the server's message.

The expected message is the real server's: server.adapters.parse_observation (after the
wire round trip, as the server decodes it). The socket is a small in-thread server that
sends ricl-serve's metadata frame and answers each frame with that same parse.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import websockets.sync.server

from client import schema, wire
from client.contract import ObservationError
from client.errors import ServerError
from client.websocket_policy import ObservationRefused, WebsocketPolicy
from server.adapters import parse_observation

LIMITS = {"max_message_bytes": 1 << 20, "max_image_side": 64}
RICL_METADATA = {"server": "ricl-serve", "policy": "fake", "limits": LIMITS}


def _image(height: int = 16, width: int = 16, dtype: type = np.uint8) -> np.ndarray:
    return np.full((height, width, 3), 7, dtype)


def canonical(**override: Any) -> dict[str, Any]:
    obs: dict[str, Any] = {key: _image() for key in schema.IMAGE_KEYS}
    obs[schema.STATE] = np.zeros(8, np.float32)
    obs.update(override)
    return obs


def droid(**override: Any) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "observation/exterior_image_1_left": _image(),
        "observation/wrist_image_left": _image(),
        "observation/joint_position": np.zeros(7, np.float32),
        "observation/gripper_position": np.zeros(1, np.float32),
    }
    obs.update(override)
    return obs


def ricl(**override: Any) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "query_top_image": _image(),
        "query_right_image": _image(),
        "query_wrist_image": _image(),
        "query_state": np.zeros(8, np.float32),
    }
    obs.update(override)
    return obs


def _without(obs: dict[str, Any], key: str) -> dict[str, Any]:
    return {k: v for k, v in obs.items() if k != key}


LONG_PROMPT = "x" * (schema.MAX_PROMPT_CHARS + 1)
BAD_OBSERVATIONS: dict[str, Callable[[], Any]] = {
    "not a map": lambda: [1, 2, 3],
    "no state key": lambda: _without(canonical(), schema.STATE),
    "missing side image": lambda: _without(canonical(), schema.SIDE_IMAGE),
    "float64 image": lambda: canonical(**{schema.TOP_IMAGE: _image(dtype=np.float64)}),
    "gray image": lambda: canonical(**{schema.WRIST_IMAGE: np.zeros((16, 16, 1), np.uint8)}),
    "image as a list": lambda: canonical(**{schema.TOP_IMAGE: _image().tolist()}),
    "tiny image": lambda: canonical(**{schema.SIDE_IMAGE: _image(4, 16)}),
    "image over the reported side": lambda: canonical(**{schema.TOP_IMAGE: _image(16, 65)}),
    "NaN state": lambda: canonical(**{schema.STATE: np.full(8, np.nan, np.float32)}),
    "state in degrees": lambda: canonical(**{schema.STATE: np.full(8, 1e4, np.float32)}),
    "state shape (7,)": lambda: canonical(**{schema.STATE: np.zeros(7, np.float32)}),
    "text state": lambda: canonical(**{schema.STATE: ["a"] * 8}),
    "prompt too long": lambda: canonical(prompt=LONG_PROMPT),
    "prompt not a string": lambda: canonical(prompt=5),
    "task with a slash": lambda: canonical(task="Bad/Task"),
    "task with a trailing newline": lambda: canonical(task="stack\n"),
    "droid without gripper": lambda: _without(droid(), "observation/gripper_position"),
    "droid joints (6,)": lambda: droid(**{"observation/joint_position": np.zeros(6)}),
    "droid no wrist image": lambda: _without(droid(), "observation/wrist_image_left"),
    "ricl prompt too long": lambda: ricl(query_prompt=LONG_PROMPT),
    "ricl float32 image": lambda: ricl(query_top_image=_image(dtype=np.float32)),
}
GOOD_OBSERVATIONS: dict[str, Callable[[], Any]] = {
    "canonical with prompt and task": lambda: canonical(prompt="stack", task="stack-cubes"),
    "droid without a side camera": droid,
    "ricl": ricl,
    "state as a list": lambda: canonical(**{schema.STATE: [0.5] * 8}),
    "image at the reported side": lambda: canonical(**{schema.TOP_IMAGE: _image(16, 64)}),
}


def server_refusal(obs: Any, max_image_side: int = LIMITS["max_image_side"]) -> str | None:
    """What the server answers as a text frame (None: it accepts the observation)."""
    try:
        parse_observation(wire.unpackb(wire.packb(obs)), max_image_side)
    except ObservationError as exc:
        return str(exc)
    return None


class ContractServer:
    """Sends ``metadata``, then answers every frame as the server's parse does; counts frames."""

    def __init__(self, metadata: dict[str, Any]) -> None:
        self.metadata = metadata
        self.max_image_side = metadata.get("limits", {}).get(
            "max_image_side", schema.MAX_IMAGE_SIDE
        )
        self.frames = 0
        self._server = websockets.sync.server.serve(self._handle, "127.0.0.1", 0, max_size=None)
        self.url = f"ws://127.0.0.1:{self._server.socket.getsockname()[1]}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, connection: websockets.sync.server.ServerConnection) -> None:
        connection.send(wire.packb(self.metadata))
        for message in connection:
            self.frames += 1
            assert isinstance(message, bytes)
            refusal = server_refusal(wire.unpackb(message), self.max_image_side)
            reply = {"actions": np.zeros((schema.HORIZON, schema.ACTION_DIM), np.float32)}
            connection.send(refusal if refusal is not None else wire.packb(reply))

    def stop(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=30)


Serve = Callable[[dict[str, Any]], ContractServer]


@pytest.fixture
def serve() -> Iterator[Serve]:
    """Starts ContractServers with the given metadata; stops them after the test."""
    started: list[ContractServer] = []

    def start(metadata: dict[str, Any]) -> ContractServer:
        started.append(ContractServer(metadata))
        return started[-1]

    yield start
    for running in started:
        running.stop()


@pytest.fixture
def server(serve: Serve) -> ContractServer:
    return serve(RICL_METADATA)


@pytest.fixture
def policy(server: ContractServer) -> Iterator[WebsocketPolicy]:
    with WebsocketPolicy(server.url, timeout_s=30) as connected:
        yield connected


@pytest.mark.parametrize("case", sorted(BAD_OBSERVATIONS))
def test_bad_observations_are_refused_locally_with_the_servers_message(
    case: str, server: ContractServer, policy: WebsocketPolicy
) -> None:
    obs = BAD_OBSERVATIONS[case]()
    expected = server_refusal(obs)
    assert expected is not None, "the table's observation must be one the server refuses"
    with pytest.raises(ObservationRefused) as refused:
        policy.infer(obs)
    assert refused.value.detail == expected
    assert expected in str(refused.value) and "not sent" in str(refused.value)
    assert refused.value.status is None
    # Caught as a text frame is (ServerError, a RuntimeError) and as the contract's error.
    assert isinstance(refused.value, ServerError | RuntimeError | ObservationError)
    assert server.frames == 0


@pytest.mark.parametrize("case", sorted(GOOD_OBSERVATIONS))
def test_good_observations_are_sent_and_served(
    case: str, server: ContractServer, policy: WebsocketPolicy
) -> None:
    obs = GOOD_OBSERVATIONS[case]()
    assert server_refusal(obs) is None
    assert policy.infer(obs)["actions"].shape == (schema.HORIZON, schema.ACTION_DIM)
    assert server.frames == 1


def test_message_over_the_reported_size_limit_is_refused_locally(serve: Serve) -> None:
    server = serve({**RICL_METADATA, "limits": {**LIMITS, "max_message_bytes": 1000}})
    policy = WebsocketPolicy(server.url, timeout_s=30)
    with (
        policy,
        pytest.raises(ObservationRefused, match=r"message is \d+ bytes; the limit is 1000"),
    ):
        policy.infer(canonical())
    assert server.frames == 0


def test_without_reported_limits_the_default_image_side_applies(serve: Serve) -> None:
    server = serve({"server": "ricl-serve"})
    wide = canonical(**{schema.TOP_IMAGE: _image(8, schema.MAX_IMAGE_SIDE + 1)})
    with WebsocketPolicy(server.url, timeout_s=30) as policy:
        assert policy.infer(canonical(**{schema.TOP_IMAGE: _image(16, 65)}))["actions"].size
        with pytest.raises(ObservationRefused) as refused:
            policy.infer(wide)
    assert refused.value.detail == server_refusal(wide, schema.MAX_IMAGE_SIDE)
    assert server.frames == 1


def test_other_openpi_servers_get_every_observation_unchecked(serve: Serve) -> None:
    """Other openpi servers take other keys: only ricl-serve's metadata turns the check on."""
    server = serve({"policy": "someone else's"})
    policy = WebsocketPolicy(server.url, timeout_s=30)
    with policy, pytest.raises(ServerError) as answered:
        policy.infer({"observation/image": _image()})
    assert not isinstance(answered.value, ObservationRefused)
    assert server.frames == 1
