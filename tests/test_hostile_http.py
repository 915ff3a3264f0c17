"""Hostile and careless HTTP clients, in process (issue 16, items 2, 5 and 8).

Bodies are fed to the app through a raw ASGI `receive` that counts what the app
consumed, so "refused without reading the body" is checked directly, not timed.
"""

from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi import FastAPI
from fastapi.testclient import TestClient

from client import cli, schema
from client.demos import DemoFormatError
from client.rest import RestClient
from client.schema import MAX_ABS_VALUE, MAX_PROMPT_CHARS
from client.wire import WireError, packb, unpackb
from server.app import UNGUARDED_WARNING, create_app, startup_warnings
from server.routers.tasks import TASK_BODY_LIMIT
from server.settings import Settings, misnamed_key_warning
from tests.test_security import GOOD, MSGPACK, all_routes, concrete
from tests.test_security import secured as secured  # the fixture: task 'cube' with a demo

MiB = 2**20


@dataclass
class AsgiReply:
    status: int
    headers: dict[bytes, bytes]
    body: bytes
    chunks_read: int  # request-body messages the app took from `receive`


@dataclass
class BodyFeed:
    """`receive` for an ASGI app: `count` chunks of `chunk`, then a disconnect."""

    chunk: bytes
    count: int
    read: int = 0
    sent: list[dict] = field(default_factory=list)

    async def receive(self) -> dict:
        if self.read < self.count:
            self.read += 1
            return {"type": "http.request", "body": self.chunk, "more_body": self.read < self.count}
        return {"type": "http.disconnect"}

    async def send(self, message: dict) -> None:
        self.sent.append(message)


def asgi_call(
    app: FastAPI, method: str, path: str, headers: dict[str, str], feed: BodyFeed
) -> AsgiReply:
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 1234),
        "server": ("testserver", 80),
    }
    asyncio.run(asyncio.wait_for(app(scope, feed.receive, feed.send), timeout=60))
    start = next(m for m in feed.sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in feed.sent if m["type"] == "http.response.body")
    return AsgiReply(start["status"], dict(start["headers"]), body, feed.read)


def hundred_mb_json() -> tuple[dict[str, str], BodyFeed]:
    feed = BodyFeed(chunk=b" " * MiB, count=100)  # 100 MB of JSON whitespace
    headers = {"content-type": "application/json", "content-length": str(100 * MiB)}
    return headers, feed


# ---- item 2: the key before any body, JSON bodies capped -------------------------------


def test_a_100_mb_json_body_without_key_is_refused_unread(secured: TestClient) -> None:
    headers, feed = hundred_mb_json()
    reply = asgi_call(secured.app, "PUT", "/v1/tasks/cube", headers, feed)
    assert reply.status == 401, reply.body
    assert reply.chunks_read == 0
    # The body was never read, so the connection must not stay open for it.
    assert reply.headers.get(b"connection") == b"close"


def test_every_route_with_a_body_checks_the_key_before_reading_it(secured: TestClient) -> None:
    routes = [(m, p) for m, p in all_routes(secured.app) if m in ("POST", "PUT", "PATCH")]
    assert ("PUT", "/v1/tasks/{task_id}") in routes
    for method, path in routes:
        headers, feed = hundred_mb_json()
        reply = asgi_call(secured.app, method, concrete(path), headers, feed)
        assert (reply.status, reply.chunks_read) == (401, 0), (method, path)


def test_an_oversized_task_body_gets_413_naming_the_limit(secured: TestClient) -> None:
    feed = BodyFeed(chunk=b" " * 4096, count=10_000)  # 40 MB, chunked: no content-length
    headers = {**GOOD, "content-type": "application/json", "transfer-encoding": "chunked"}
    reply = asgi_call(secured.app, "PUT", "/v1/tasks/cube", headers, feed)
    assert reply.status == 413, reply.body
    assert str(TASK_BODY_LIMIT) in reply.body.decode()
    assert reply.chunks_read <= TASK_BODY_LIMIT // 4096 + 1
    declared = {**GOOD, "content-type": "application/json", "content-length": str(100 * MiB)}
    reply = asgi_call(secured.app, "PUT", "/v1/tasks/cube", declared, hundred_mb_json()[1])
    assert (reply.status, reply.chunks_read) == (413, 0)


def test_the_task_body_limit_fits_the_longest_valid_body(secured: TestClient) -> None:
    spec = {"prompt": "\U0001f600" * MAX_PROMPT_CHARS, "description": "\U0001f600" * 10_000}
    # ensure_ascii (json.dumps' default) escapes each as a 12-byte surrogate pair
    response = secured.put(
        "/v1/tasks/emoji",
        content=json.dumps(spec).encode(),
        headers={**GOOD, "content-type": "application/json"},
    )
    assert response.status_code == 200, response.text
    bad = secured.put("/v1/tasks/emoji", content=b"{not json", headers=GOOD)
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"][0] == "body"


# ---- item 5: no client string becomes a metric label; prompts capped ---------------------


def test_junk_methods_and_paths_do_not_grow_the_metrics(secured: TestClient) -> None:
    for i in range(40):
        secured.request(f"JUNK{i}", "/v1/tasks/cube", headers=GOOD)
        secured.get(f"/no-such-route-{i}", headers=GOOD)
    text = secured.get("/metrics", headers=GOOD).text
    assert "JUNK" not in text and "no-such-route" not in text
    routes = {
        line.split('route="')[1].split('"')[0] for line in text.splitlines() if 'route="' in line
    }
    assert "other /v1/tasks/{task_id}" in routes and "GET unmatched" in routes
    assert len(routes) < 20, sorted(routes)


def test_an_observation_prompt_over_the_limit_is_refused(secured: TestClient) -> None:
    obs = observation_from(make_demo(steps=6, size=32), 1, prompt="x" * (MAX_PROMPT_CHARS + 1))
    response = secured.post("/v1/tasks/cube/infer", content=packb(obs), headers={**GOOD, **MSGPACK})
    assert response.status_code == 422
    assert str(MAX_PROMPT_CHARS) in response.json()["detail"]
    obs[schema.PROMPT] = "x" * MAX_PROMPT_CHARS
    response = secured.post("/v1/tasks/cube/infer", content=packb(obs), headers={**GOOD, **MSGPACK})
    assert response.status_code == 200, response.text


# ---- item 8: small ones ----------------------------------------------------------------


def test_a_task_id_with_a_trailing_newline_is_refused(secured: TestClient, tmp_path: Path) -> None:
    response = secured.put("/v1/tasks/cube2%0A", json={"prompt": "p"}, headers=GOOD)
    assert response.status_code == 422, response.text
    assert "invalid task id" in response.json()["detail"]
    assert sorted(p.name for p in (tmp_path / "data" / "tasks").iterdir()) == ["cube"]


@pytest.mark.parametrize(
    "path", ["/v1/tasks/cube/demos/%2E%2E", "/v1/tasks/cube/demos/%2e", "/v1/tasks/%2E%2E"]
)
def test_the_server_refuses_dot_segments(secured: TestClient, path: str) -> None:
    response = secured.delete(path, headers=GOOD)
    assert response.status_code == 400, response.text
    assert "dot segments" in response.json()["detail"]
    assert secured.get("/v1/tasks/cube", headers=GOOD).status_code == 200


def _recording_client() -> tuple[RestClient, list[httpx.Request]]:
    sent: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(request)
        return httpx.Response(200, json={})

    return RestClient("http://ricl.test", transport=httpx.MockTransport(handler)), sent


@pytest.mark.parametrize("demo_id", ["..", ".", "", "a/b", "demo-000001\n"])
def test_the_client_validates_demo_ids_before_building_urls(demo_id: str) -> None:
    rest, sent = _recording_client()
    with pytest.raises(DemoFormatError, match="demo id"):
        rest.delete_demo("cube", demo_id)
    with pytest.raises(DemoFormatError, match="task id"):
        rest.delete_task("cube\n")
    assert sent == []


def test_ricl_demo_delete_dot_dot_deletes_nothing(monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # type: ignore[no-untyped-def]
    rest, sent = _recording_client()
    monkeypatch.setattr(cli, "RestClient", lambda *args, **kwargs: rest)
    assert cli.main(["--server", "http://ricl.test", "demo", "delete", "cube", ".."]) == 1
    assert sent == []
    assert "demo id '..' is not valid" in capsys.readouterr().err


def test_a_huge_declared_shape_reports_the_true_byte_count() -> None:
    shape = [3, 2**62]  # 3 * 2**62 bytes: wraps to a negative number in int64
    message = packb({"a": {b"__ndarray__": True, b"data": b"", b"dtype": "|u1", b"shape": shape}})
    with pytest.raises(WireError) as error:
        unpackb(message)
    assert f"needs {3 * 2**62}" in str(error.value)


@pytest.mark.parametrize("value", [MAX_ABS_VALUE * 2, -1e30])
def test_observation_state_has_the_demo_state_range_check(
    secured: TestClient, value: float
) -> None:
    obs = observation_from(make_demo(steps=6, size=32), 1)
    obs[schema.STATE] = np.full(8, value, dtype=np.float32)
    response = secured.post("/v1/tasks/cube/infer", content=packb(obs), headers={**GOOD, **MSGPACK})
    assert response.status_code == 422
    assert f"{MAX_ABS_VALUE:g}" in response.json()["detail"]


# ---- one contract: RICL_API_KEYS (server) vs RICL_API_KEY (clients) -----------------------


def test_the_server_warns_when_only_the_clients_key_variable_is_set(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    assert misnamed_key_warning({"RICL_API_KEY": "k", "RICL_API_KEYS": "k"}) is None
    assert misnamed_key_warning({}) is None
    monkeypatch.setenv("RICL_API_KEY", "k")
    monkeypatch.delenv("RICL_API_KEYS", raising=False)
    settings = Settings(data_dir=tmp_path / "d", policy="retrieve-and-play", encoder=TEST_ENCODER)
    with caplog.at_level(logging.WARNING, logger="ricl.server"), TestClient(create_app(settings)):
        pass
    assert any(
        "RICL_API_KEYS" in r.getMessage() and "WITHOUT" in r.getMessage() for r in caplog.records
    )


def test_plain_uvicorn_is_told_what_it_lacks() -> None:
    settings = Settings(policy="retrieve-and-play")
    assert UNGUARDED_WARNING in startup_warnings(settings, guarded_transport=False)
    assert UNGUARDED_WARNING not in startup_warnings(settings, guarded_transport=True)
