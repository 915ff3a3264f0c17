"""An upload whose answer is lost is retried with the same Idempotency-Key: the server
stores the demo once, and the client is told which demo it is (against the real app)."""

from __future__ import annotations

import httpx
import pytest
from conftest import Forward, make_demo, served_by
from fastapi.testclient import TestClient

from client.errors import ServerError, ServerUnreachable
from client.rest import IDEMPOTENCY_KEY, RestClient


@pytest.fixture
def task(client: TestClient) -> TestClient:
    assert client.put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
    return client


class Tamper:
    """Spoils the first ``times`` demo uploads with ``spoil``; records every upload's key."""

    def __init__(self, spoil: str, times: int = 1) -> None:
        self.spoil, self.times = spoil, times
        self.keys: list[str] = []

    def __call__(self, forward: Forward) -> Forward:
        def exchange(request: httpx.Request) -> httpx.Response:
            if not request.url.path.endswith("/demos") or request.method != "POST":
                return forward(request)
            self.keys.append(request.headers[IDEMPOTENCY_KEY])
            if len(self.keys) > self.times:
                return forward(request)
            if self.spoil == "refused":
                raise httpx.ConnectError("connection refused", request=request)
            if self.spoil == "busy":
                return httpx.Response(503, headers={"Retry-After": "7"}, json={"detail": "busy"})
            forward(request)  # stored, but the acknowledgement never arrives
            raise httpx.ReadError("connection reset by peer", request=request)

        return exchange


def _rest(task: TestClient, tamper: Tamper, sleeps: list[float]) -> RestClient:
    return RestClient("http://ricl.test", transport=served_by(task, tamper), sleep=sleeps.append)


def _demo_ids(task: TestClient) -> list[str]:
    return [d["demo_id"] for d in task.get("/v1/tasks/t/demos").json()["demos"]]


def test_a_lost_acknowledgement_neither_duplicates_nor_loses_the_demo(task: TestClient) -> None:
    tamper, sleeps = Tamper("lost", times=2), []
    answer = _rest(task, tamper, sleeps).upload_demo("t", make_demo(steps=4))
    assert _demo_ids(task) == [answer["demo_id"]] == ["demo-000001"]
    assert len(tamper.keys) == 3 and len(set(tamper.keys)) == 1  # one key, reused
    assert sleeps == [1.0, 2.0]  # backing off


def test_every_demo_gets_its_own_key(task: TestClient) -> None:
    tamper = Tamper("lost", times=0)
    rest = _rest(task, tamper, [])
    rest.upload_demos("t", [make_demo(steps=3, seed=s) for s in range(2)], progress=False)
    assert len(set(tamper.keys)) == 2 and len(_demo_ids(task)) == 2


def test_a_busy_server_is_retried_after_its_retry_after(task: TestClient) -> None:
    tamper, sleeps = Tamper("busy"), []
    _rest(task, tamper, sleeps).upload_demo("t", make_demo(steps=4))
    assert sleeps == [7.0] and _demo_ids(task) == ["demo-000001"]


def test_nothing_sent_or_a_refusal_is_not_retried(task: TestClient) -> None:
    tamper, sleeps = Tamper("refused"), []
    with pytest.raises(ServerUnreachable):
        _rest(task, tamper, sleeps).upload_demo("t", make_demo(steps=4))
    assert sleeps == [] and len(tamper.keys) == 1
    rest = _rest(task, Tamper("lost", times=0), sleeps)
    with pytest.raises(ServerError) as refused:
        rest.upload_demo("no-such-task", make_demo(steps=4))
    assert refused.value.status == 404 and sleeps == []


def test_retries_give_up_after_their_limit(task: TestClient) -> None:
    tamper, sleeps = Tamper("busy", times=10), []
    with pytest.raises(ServerError) as busy:
        _rest(task, tamper, sleeps).upload_demo("t", make_demo(steps=4))
    assert busy.value.status == 503 and len(tamper.keys) == 4 and len(sleeps) == 3
