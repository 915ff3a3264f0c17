"""RestClient against an in-memory fake of the /v1 API served through httpx.MockTransport."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import httpx
import numpy as np
import pytest

from client import schema, wire
from client.demos import DemoFormatError, save_demo
from client.errors import ServerError, ServerUnreachable
from client.rest import MSGPACK, NPZ, RestClient


def tiny_demo(steps: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    images = {k: rng.integers(0, 255, (steps, 16, 16, 3), np.uint8) for k in schema.IMAGE_KEYS}
    return {
        **images,
        schema.STATE: rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        schema.ACTIONS: rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
    }


class FakeApi:
    """Just enough of the server contract to check what the client sends and parses."""

    def __init__(self, api_key: str | None = None) -> None:
        self.api_key = api_key
        self.tasks: dict[str, dict] = {}
        self.demos: dict[str, list[dict]] = {}
        self.requests: list[httpx.Request] = []
        self.fail_upload_at: int | None = None

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        if self.api_key and request.headers.get("Authorization") != f"Api-Key {self.api_key}":
            return httpx.Response(401, json={"detail": "missing or wrong API key"})
        path, method = request.url.path, request.method
        if path == "/healthz":
            return httpx.Response(200, text="OK")
        if path == "/v1/info":
            return httpx.Response(200, json={"policy": "fake", "horizon": 15})
        if path == "/v1/tasks" and method == "GET":
            return httpx.Response(200, json={"tasks": list(self.tasks.values())})
        match = re.fullmatch(r"/v1/tasks/([^/]+)(?:/(demos|infer))?(?:/([^/]+))?", path)
        if not match:
            return httpx.Response(404, json={"detail": "Not Found"})
        task_id, sub, demo_id = match.groups()
        if sub is None:
            return self._task(method, task_id, request)
        if task_id not in self.tasks:
            return httpx.Response(404, json={"detail": f"no task {task_id!r}; create it first"})
        if sub == "infer":
            obs = wire.unpackb(request.content)
            reply = {"actions": np.tile(obs[schema.STATE], (15, 1)), "server_timing": {"x": 1}}
            return httpx.Response(200, content=wire.packb(reply))
        return self._demos(method, task_id, demo_id, request)

    def _task(self, method: str, task_id: str, request: httpx.Request) -> httpx.Response:
        if method == "PUT":
            body = json.loads(request.content)
            if not body.get("prompt"):
                detail = [{"loc": ["body", "prompt"], "msg": "Field required"}]
                return httpx.Response(422, json={"detail": detail})
            self.tasks[task_id] = {"task_id": task_id, "num_demos": 0, "num_steps": 0, **body}
            self.demos.setdefault(task_id, [])
            return httpx.Response(200, json=self.tasks[task_id])
        if task_id not in self.tasks:
            return httpx.Response(404, json={"detail": f"no task {task_id!r}"})
        if method == "DELETE":
            del self.tasks[task_id]
            return httpx.Response(200, json={"deleted": task_id})
        return httpx.Response(200, json=self.tasks[task_id])

    def _demos(
        self, method: str, task_id: str, demo_id: str | None, request: httpx.Request
    ) -> httpx.Response:
        demos = self.demos[task_id]
        if method == "GET":
            return httpx.Response(200, json={"demos": demos})
        if method == "DELETE":
            if demo_id not in [d["demo_id"] for d in demos]:
                return httpx.Response(404, json={"detail": f"no demo {demo_id!r}"})
            demos[:] = [d for d in demos if d["demo_id"] != demo_id]
            return httpx.Response(200, json={"deleted": demo_id})
        if self.fail_upload_at is not None and len(demos) == self.fail_upload_at:
            return httpx.Response(413, json={"detail": "demo upload is too large"})
        content_type = request.headers["Content-Type"]
        if content_type == MSGPACK:
            demo = wire.unpackb(request.content)
        elif content_type == NPZ:
            with np.load(io.BytesIO(request.content), allow_pickle=False) as npz:
                demo = {key: npz[key] for key in npz.files}
        else:
            return httpx.Response(415, json={"detail": f"unsupported {content_type}"})
        entry = {"demo_id": f"demo-{len(demos) + 1:06d}", "steps": len(demo[schema.ACTIONS])}
        demos.append({**entry, "keys": sorted(demo), "content_type": content_type})
        self.tasks[task_id]["num_demos"] = len(demos)
        return httpx.Response(201, json=entry)


@pytest.fixture
def api() -> FakeApi:
    return FakeApi()


@pytest.fixture
def rest(api: FakeApi) -> RestClient:
    return RestClient("http://ricl.test/", transport=httpx.MockTransport(api))


def test_health_info_and_task_lifecycle(rest: RestClient, api: FakeApi) -> None:
    assert rest.healthz()
    assert rest.info()["policy"] == "fake"
    created = rest.put_task("stack-cubes", "stack the cubes", description="red on blue")
    assert created["prompt"] == "stack the cubes"
    assert json.loads(api.requests[-1].content) == {
        "prompt": "stack the cubes",
        "description": "red on blue",
    }
    assert rest.get_task("stack-cubes")["task_id"] == "stack-cubes"
    assert [t["task_id"] for t in rest.list_tasks()] == ["stack-cubes"]
    assert rest.find_task("nope") is None
    rest.delete_task("stack-cubes")
    assert rest.list_tasks() == []


def test_http_errors_carry_detail_and_status(rest: RestClient) -> None:
    with pytest.raises(ServerError, match="no task 'ghost'") as error:
        rest.get_task("ghost")
    assert error.value.status == 404 and error.value.detail == "no task 'ghost'"
    with pytest.raises(ServerError, match=r"body\.prompt: Field required") as error:
        rest.put_task("t", "")
    assert error.value.status == 422


def test_api_key_header(api: FakeApi) -> None:
    api.api_key = "k1"
    with RestClient("http://ricl.test", transport=httpx.MockTransport(api)) as anonymous:
        with pytest.raises(ServerError, match="API key") as error:
            anonymous.list_tasks()
        assert error.value.status == 401
    with RestClient("http://ricl.test", "k1", transport=httpx.MockTransport(api)) as keyed:
        assert keyed.list_tasks() == []
    assert api.requests[-1].headers["Authorization"] == "Api-Key k1"


def test_upload_dict_as_msgpack_and_npz_as_raw_bytes(
    rest: RestClient, api: FakeApi, tmp_path: Path
) -> None:
    rest.put_task("t", "p")
    first = rest.upload_demo("t", {**tiny_demo(), schema.PROMPT: "p"})
    assert first == {"demo_id": "demo-000001", "steps": 4}
    assert api.requests[-1].headers["Content-Type"] == MSGPACK
    sent = wire.unpackb(api.requests[-1].content)
    np.testing.assert_array_equal(sent[schema.TOP_IMAGE], tiny_demo()[schema.TOP_IMAGE])
    assert sent[schema.PROMPT] == "p"

    path = save_demo(tmp_path / "demo_0000.npz", tiny_demo(steps=6))
    second = rest.upload_demo("t", path)
    assert second["steps"] == 6
    assert api.requests[-1].headers["Content-Type"] == NPZ
    assert api.requests[-1].content == path.read_bytes()
    assert [d["demo_id"] for d in rest.list_demos("t")] == ["demo-000001", "demo-000002"]
    rest.delete_demo("t", "demo-000001")
    assert [d["demo_id"] for d in rest.list_demos("t")] == ["demo-000002"]


def test_bad_demo_refused_before_any_upload(rest: RestClient, api: FakeApi) -> None:
    demo = tiny_demo()
    demo[schema.STATE] = demo[schema.STATE][:, :7]
    with pytest.raises(DemoFormatError, match=r"observation/state must have shape \(T, 8\)"):
        rest.upload_demo("t", demo)
    # Only the server's limits were asked for (GET /v1/info), nothing went up.
    assert [(r.method, r.url.path) for r in api.requests] == [("GET", "/v1/info")]


def test_upload_demos_reports_which_demo_failed(rest: RestClient, api: FakeApi) -> None:
    rest.put_task("t", "p")
    api.fail_upload_at = 2
    with pytest.raises(ServerError, match="too large") as error:
        rest.upload_demos("t", [tiny_demo(seed=i) for i in range(4)], progress=False)
    assert error.value.status == 413
    assert any("demo 2" in note and "2 demo(s)" in note for note in error.value.__notes__)
    assert len(api.demos["t"]) == 2


def test_upload_demos_from_a_generator(rest: RestClient) -> None:
    rest.put_task("t", "p")
    results = rest.upload_demos("t", (tiny_demo(seed=i) for i in range(3)), progress=True)
    assert [r["demo_id"] for r in results] == ["demo-000001", "demo-000002", "demo-000003"]


def test_infer_over_http(rest: RestClient, api: FakeApi) -> None:
    rest.put_task("t", "p")
    obs = {schema.STATE: np.full(8, 0.5, np.float32), schema.PROMPT: "p"}
    result = rest.infer("t", obs)
    assert result["actions"].shape == (15, 8)
    np.testing.assert_allclose(result["actions"][-1], 0.5)
    assert api.requests[-1].headers["Content-Type"] == MSGPACK


def test_invalid_task_id_refused_locally(rest: RestClient, api: FakeApi) -> None:
    with pytest.raises(ValueError, match="invalid task id 'Bad/Task'"):
        rest.get_task("Bad/Task")
    assert api.requests == []


def test_unreachable_server() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    with (
        RestClient("http://ricl.test", transport=httpx.MockTransport(refuse)) as rest,
        pytest.raises(ServerUnreachable, match="RICL_SERVER"),
    ):
        rest.info()
