"""One contract: the client refuses exactly the demos the server refuses, with the same words.

Each bad demo goes to the client (which must refuse it before any request) and, packed
by hand, to the server (which must answer 422); the two messages must be identical.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from conftest import make_demo, served_by
from fastapi.testclient import TestClient

from client import schema, wire
from client.demos import DemoFormatError
from client.rest import MSGPACK, RestClient

Change = Callable[[dict[str, Any]], None]


def _set(key: str, make: Callable[[dict[str, Any]], Any]) -> Change:
    return lambda demo: demo.update({key: make(demo)})


def _steps(steps: int) -> Change:
    def change(demo: dict[str, Any]) -> None:
        small = make_demo(steps=steps, size=8)
        demo.clear()
        demo.update(small)

    return change


BAD_DEMOS: dict[str, Change] = {
    "missing key": lambda d: d.pop(schema.WRIST_IMAGE),
    "ricl layout": lambda d: d.update(
        {theirs: d.pop(ours) for theirs, ours in schema.RICL_DEMO_KEYS.items()}
    ),
    "float images": _set(schema.TOP_IMAGE, lambda d: d[schema.TOP_IMAGE] / 255.0),
    "gray images": _set(schema.SIDE_IMAGE, lambda d: d[schema.SIDE_IMAGE][..., :1]),
    "one frame, not a sequence": _set(schema.WRIST_IMAGE, lambda d: d[schema.WRIST_IMAGE][0]),
    "tiny frames": _set(schema.TOP_IMAGE, lambda d: d[schema.TOP_IMAGE][:, :4, :4]),
    "frames too wide": _set(schema.SIDE_IMAGE, lambda _: np.zeros((12, 8, 2049, 3), np.uint8)),
    "image steps": _set(schema.WRIST_IMAGE, lambda d: d[schema.WRIST_IMAGE][:4]),
    "state width": _set(schema.STATE, lambda d: d[schema.STATE][:, :7]),
    "state steps": _set(schema.STATE, lambda d: d[schema.STATE][:3]),
    "state as a list": _set(schema.STATE, lambda d: d[schema.STATE].tolist()),
    "state in degrees": _set(schema.STATE, lambda d: d[schema.STATE] * 1e4),
    "text actions": _set(schema.ACTIONS, lambda d: np.full((12, 8), "a")),
    "NaN actions": _set(schema.ACTIONS, lambda _: np.full((12, 8), np.nan, np.float32)),
    "infinite state": _set(schema.STATE, lambda d: np.full_like(d[schema.STATE], np.inf)),
    "no steps": lambda d: d.update({key: value[:0] for key, value in d.items()}),
    "over the step limit": _steps(schema.MAX_DEMO_STEPS + 1),
}


@pytest.fixture
def task(client: TestClient) -> TestClient:
    assert client.put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
    return client


@pytest.fixture
def rest(task: TestClient) -> Iterator[RestClient]:
    """The RestClient, its requests served by the real app."""
    with RestClient("http://ricl.test", transport=served_by(task)) as client:
        yield client


def _server_refusal(task: TestClient, demo: dict[str, Any]) -> str:
    response = task.post(
        "/v1/tasks/t/demos", content=wire.packb(demo), headers={"content-type": MSGPACK}
    )
    assert response.status_code == 422, response.text
    return response.json()["detail"]


@pytest.mark.parametrize("case", sorted(BAD_DEMOS))
def test_client_and_server_refuse_the_same_demos_with_the_same_message(
    case: str, task: TestClient, rest: RestClient
) -> None:
    demo = make_demo(steps=12, size=16)
    BAD_DEMOS[case](demo)
    before = len(task.get("/v1/tasks/t/demos").json()["demos"])
    with pytest.raises(DemoFormatError) as refused:
        rest.upload_demo("t", demo)
    assert len(task.get("/v1/tasks/t/demos").json()["demos"]) == before  # nothing was sent
    assert str(refused.value) == _server_refusal(task, demo)


def test_a_good_demo_passes_both(task: TestClient, rest: RestClient) -> None:
    demo = make_demo(steps=12, size=16)
    assert rest.upload_demo("t", demo)["steps"] == 12
    response = task.post(
        "/v1/tasks/t/demos", content=wire.packb(demo), headers={"content-type": MSGPACK}
    )
    assert response.status_code == 201, response.text


def test_the_limits_are_defined_once() -> None:
    """The server's settings default to the contract's limits."""
    from server.settings import Settings

    settings = Settings()
    assert settings.max_demo_steps == schema.MAX_DEMO_STEPS
    assert settings.max_image_side == schema.MAX_IMAGE_SIDE
    assert settings.horizon == schema.HORIZON
