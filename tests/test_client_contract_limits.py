"""RestClient checks demos against the limits the server reports (GET /v1/info), not the
defaults: an operator's raised limit lets through what the server takes, a lowered one
refuses locally what the server would refuse, with its message (against the real app).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import TEST_ENCODER, Forward, make_demo, served_by
from fastapi.testclient import TestClient

from client import schema, wire
from client.contract import DEFAULT_LIMITS, DemoLimits
from client.demos import DemoFormatError
from client.rest import MSGPACK, RestClient
from server.app import create_app
from server.settings import Settings

WIDE_SIDE = schema.MAX_IMAGE_SIDE + 52  # over the default side, within the raised one


def wide_demo(steps: int = 2) -> dict[str, np.ndarray]:
    demo = make_demo(steps=steps, size=8)
    demo[schema.SIDE_IMAGE] = np.full((steps, 8, WIDE_SIDE, 3), 90, np.uint8)
    return demo


class InfoCounter:
    """Counts the client's GET /v1/info requests."""

    def __init__(self) -> None:
        self.info_requests = 0

    def __call__(self, forward: Forward) -> Forward:
        def exchange(request: httpx.Request) -> httpx.Response:
            self.info_requests += request.url.path == "/v1/info"
            return forward(request)

        return exchange


@pytest.fixture
def app_with(tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """An app with the given limits (RICL_* settings), its task 't' created."""
    opened: list[TestClient] = []

    def start(**limits: Any) -> TestClient:
        settings = Settings(
            data_dir=tmp_path / f"data-{len(opened)}",
            policy="retrieve-and-play",
            encoder=TEST_ENCODER,
            **limits,
        )
        opened.append(TestClient(create_app(settings)).__enter__())
        assert opened[-1].put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
        return opened[-1]

    yield start
    for app in opened:
        app.__exit__(None, None, None)


def _demo_count(app: TestClient) -> int:
    return len(app.get("/v1/tasks/t/demos").json()["demos"])


def test_a_raised_image_side_lets_through_what_the_server_takes(
    app_with: Callable[..., TestClient], tmp_path: Path
) -> None:
    app = app_with(max_image_side=4096)
    counter = InfoCounter()
    with RestClient("http://ricl.test", transport=served_by(app, counter)) as rest:
        assert rest.demo_limits() == DemoLimits(DEFAULT_LIMITS.max_steps, 4096)
        assert rest.upload_demo("t", wide_demo())["steps"] == 2
        path = tmp_path / "demo_0000.npz"
        np.savez(path, **wide_demo(steps=3))  # save_demo checks the default limits
        assert rest.upload_demo("t", path)["steps"] == 3
    assert _demo_count(app) == 2
    assert counter.info_requests == 1  # read once per client, then cached


def test_a_lowered_step_limit_is_refused_locally_with_the_servers_message(
    app_with: Callable[..., TestClient],
) -> None:
    app = app_with(max_demo_steps=10)
    demo = make_demo(steps=12, size=16)
    with (
        RestClient("http://ricl.test", transport=served_by(app)) as rest,
        pytest.raises(DemoFormatError, match="the limit is 10") as refused,
    ):
        rest.upload_demo("t", demo)
    assert _demo_count(app) == 0  # nothing was sent
    answer = app.post(
        "/v1/tasks/t/demos", content=wire.packb(demo), headers={"content-type": MSGPACK}
    )
    assert answer.status_code == 422
    assert str(refused.value) == answer.json()["detail"]


def test_the_default_limits_when_the_server_reports_none() -> None:
    def no_info(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/v1/info":
            return httpx.Response(404, json={"detail": "Not Found"})
        return httpx.Response(201, json={"demo_id": "demo-000001", "steps": 2})

    with RestClient("http://ricl.test", transport=httpx.MockTransport(no_info)) as rest:
        assert rest.demo_limits() == DEFAULT_LIMITS
        with pytest.raises(DemoFormatError, match="sides must be between"):
            rest.upload_demo("t", wide_demo())


def test_limits_given_to_the_client_are_used_without_asking() -> None:
    def nothing_but_uploads(request: httpx.Request) -> httpx.Response:
        assert request.url.path == "/v1/tasks/t/demos", request.url.path
        return httpx.Response(201, json={"demo_id": "demo-000001", "steps": 2})

    limits = DemoLimits(max_steps=5, max_image_side=4096)
    transport = httpx.MockTransport(nothing_but_uploads)
    with RestClient("http://ricl.test", transport=transport, demo_limits=limits) as rest:
        assert rest.upload_demo("t", wide_demo())["steps"] == 2
        with pytest.raises(DemoFormatError, match="the limit is 5"):
            rest.upload_demo("t", make_demo(steps=6, size=8))
