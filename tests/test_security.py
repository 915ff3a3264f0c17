"""Security: every route needs the API key (except a fixed open set), no internals leak to
clients, ids cannot walk the file system, and no code path unpickles.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.routing import BaseRoute, WebSocketRoute
from starlette.testclient import WebSocketDenialResponse

from client.wire import packb
from server.app import create_app
from server.settings import Settings

REPO_ROOT = Path(__file__).resolve().parent.parent
KEY = "s3cret-key"
GOOD = {"authorization": f"Api-Key {KEY}"}
BAD_HEADERS: list[dict[str, str]] = [
    {},
    {"authorization": "Api-Key wrong"},
    {"authorization": f"Bearer {KEY}"},
    {"authorization": "Api-Key"},
    {"authorization": "Api-Key "},
    {"authorization": f"Api-Key {KEY}x"},
    {"authorization": f"Api-Key {KEY[:-1]}"},
]
# Open without a key: liveness for load balancers (server/routers/health.py), FastAPI's
# docs (the spec describes the API, it holds no data) and the console's static files (the
# page asks for the key and fetches everything else with it). Anything else must refuse.
CONSOLE_ROUTES = {"/ui", "/ui/", "/ui/console.js", "/ui/console.css"}
OPEN_ROUTES = {"/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
OPEN_ROUTES |= CONSOLE_ROUTES
MSGPACK = {"content-type": "application/msgpack"}
PATH_VALUES = {"task_id": "cube", "demo_id": "demo-000001", "step": "0", "query_id": "1"}


def walk_routes(routes: list[BaseRoute], prefix: str = "") -> Iterator[tuple[str, BaseRoute]]:
    """Every route of the app with its full path, through included routers of any FastAPI."""
    for route in routes:
        original = getattr(route, "original_router", None)
        if original is not None:  # FastAPI >= 0.16x keeps included routers as one route
            yield from walk_routes(original.routes, prefix + route.include_context.prefix)
        elif hasattr(route, "routes") and not hasattr(route, "path_regex"):
            yield from walk_routes(route.routes, prefix)
        else:
            yield prefix + route.path, route


def all_routes(app: FastAPI) -> list[tuple[str, str]]:
    """(method or 'WS', path) for every route."""
    found = []
    for path, route in walk_routes(app.router.routes):
        if isinstance(route, WebSocketRoute) or type(route).__name__ == "APIWebSocketRoute":
            found.append(("WS", path))
        else:
            found.extend((m, path) for m in sorted(route.methods or []) if m != "HEAD")
    return found


def concrete(path: str) -> str:
    for name, value in PATH_VALUES.items():
        path = path.replace("{" + name + "}", value)
    assert "{" not in path, f"a path parameter this test does not know: {path}"
    return path


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path / "data", policy="retrieve-and-play", encoder=TEST_ENCODER, api_keys=KEY
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert client.put("/v1/tasks/cube", json={"prompt": "p"}, headers=GOOD).status_code == 200
        demo = packb(make_demo(steps=6, size=32))
        response = client.post("/v1/tasks/cube/demos", content=demo, headers={**GOOD, **MSGPACK})
        assert response.status_code == 201
        yield client


def refuses(client: TestClient, method: str, path: str, headers: dict[str, str]) -> bool:
    if method == "WS":
        try:
            with client.websocket_connect(path, headers=headers):
                return False
        except WebSocketDenialResponse as denial:
            assert denial.status_code == 401, (path, denial.status_code)
            assert "Api-Key" in denial.json()["detail"]
            return True
    body: dict[str, Any] = {}
    if method in ("PUT", "POST"):
        body = {"json": {"prompt": "p"}}
    response = client.request(method, path, headers=headers, **body)
    if response.status_code == 401:
        assert response.json() == {"detail": response.json()["detail"]}
        assert "Api-Key" in response.json()["detail"]
        assert response.headers.get("www-authenticate") == "Api-Key"
        return True
    return False


def open_routes(client: TestClient) -> set[tuple[str, str]]:
    """Routes that answer at least one bad key without a 401 (and check: open = never 401)."""
    found = set()
    for method, path in all_routes(client.app):
        refused = [refuses(client, method, concrete(path), headers) for headers in BAD_HEADERS]
        if not all(refused):
            assert not any(refused), f"{method} {path} refuses some bad keys only: {refused}"
            found.add((method, path))
    return found


def test_every_route_refuses_missing_and_wrong_keys(secured: TestClient) -> None:
    routes = all_routes(secured.app)
    assert ("WS", "/infer") in routes and ("WS", "/") in routes
    assert ("POST", "/v1/tasks/{task_id}/demos") in routes
    assert {path for _, path in open_routes(secured)} == OPEN_ROUTES


def test_a_route_added_without_auth_is_caught(secured: TestClient) -> None:
    @secured.app.get("/v1/forgot-auth")
    def forgot() -> dict[str, str]:
        return {"leaked": "yes"}

    assert ("GET", "/v1/forgot-auth") in open_routes(secured)


def test_valid_key_is_accepted_on_every_route(secured: TestClient) -> None:
    """The refusals above are about the key: the same calls with the key are not 401."""
    for method, path in all_routes(secured.app):
        if method == "DELETE":
            continue  # would delete the fixture's task; its auth is covered above
        assert not refuses(secured, method, concrete(path), GOOD), (method, path)


# ---- no internals leak -----------------------------------------------------------------

LEAK_PATTERNS = [
    re.compile(p)
    for p in (
        r"Traceback",
        r"/work/",
        r"/tmp/",
        r"/home/",
        r"site-packages",
        r"\.py\b",
        r"File \"",
        r"RuntimeError",
        r"secret-internal",
    )
]


def assert_no_leak(text: str, data_dir: Path) -> None:
    for pattern in LEAK_PATTERNS:
        assert not pattern.search(text), f"{pattern.pattern!r} leaked to the client: {text!r}"
    assert str(data_dir) not in text and str(REPO_ROOT) not in text


@pytest.fixture
def exploding(tmp_path: Path) -> Iterator[tuple[TestClient, Path]]:
    """A server whose policy raises an internal error naming a file path."""
    data_dir = tmp_path / "data"
    settings = Settings(data_dir=data_dir, policy="retrieve-and-play", encoder=TEST_ENCODER)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        client.put("/v1/tasks/cube", json={"prompt": "p"})
        client.post("/v1/tasks/cube/demos", content=packb(make_demo(6, 32)), headers=MSGPACK)
        state = client.app.state.ricl

        def explode(*args: Any, **kwargs: Any) -> Any:
            raise RuntimeError(f"secret-internal failure reading {data_dir}/tasks/cube/x.py")

        state.policy.infer_batch = explode
        yield client, data_dir


def test_internal_errors_over_http_leak_nothing(exploding: tuple[TestClient, Path]) -> None:
    client, data_dir = exploding
    obs = packb(observation_from(make_demo(6, 32), 1))
    response = client.post("/v1/tasks/cube/infer", content=obs, headers=MSGPACK)
    assert response.status_code == 500
    assert response.headers["content-type"].startswith("application/json")
    assert set(response.json()) == {"detail"} and response.json()["detail"]
    assert_no_leak(response.text, data_dir)
    assert client.get("/healthz").status_code == 200  # and the server carries on


def test_internal_errors_over_websocket_leak_nothing(exploding: tuple[TestClient, Path]) -> None:
    client, data_dir = exploding
    obs = packb(observation_from(make_demo(6, 32), 1))
    with client.websocket_connect("/infer?task=cube") as ws:
        ws.receive_bytes()
        ws.send_bytes(obs)
        message = ws.receive_text()
        assert "internal" in message
        assert_no_leak(message, data_dir)


def test_client_errors_name_no_server_paths(client: TestClient, settings: Settings) -> None:
    """Every kind of refusal says what is wrong without naming files on the server."""
    client.put("/v1/tasks/cube", json={"prompt": "p"})
    responses = [
        client.get("/v1/tasks/nope"),
        client.put("/v1/tasks/BAD", json={"prompt": "p"}),
        client.put("/v1/tasks/cube", json={"nope": 1}),
        client.delete("/v1/tasks/cube/demos/demo-000042"),
        client.post("/v1/tasks/cube/demos", content=b"PKxx", headers={"content-type": "x/y"}),
        client.post("/v1/tasks/cube/demos", content=b"PK\x03\x04broken", headers={}),
        client.post("/v1/tasks/cube/infer", content=b"\xc1", headers=MSGPACK),
        client.post("/v1/tasks/cube/infer", content=packb({"a": 1}), headers=MSGPACK),
        client.get("/no/such/route"),
    ]
    for response in responses:
        assert 400 <= response.status_code < 500, response.text
        assert set(response.json()) == {"detail"}, response.text
        assert_no_leak(response.text, settings.data_dir)


# ---- ids cannot walk the file system ----------------------------------------------------

# Literal "." and ".." segments are resolved by every HTTP client before sending (httpx too),
# so the server only ever sees them percent-encoded: those are what is tried here.
TRAVERSALS = [
    "%2e%2e",
    "%2E%2E%2F%2E%2E",
    "..%2F..%2Fetc",
    "..%5C..%5Cetc",
    "%2e%2e%2fvictim",
    "%2e",
    "cube%00",
    "%00",
    "cube%2F..%2F..%2Fvictim",
    "~",
    "CON",
    ".staging-x",
    ".trash-cube",
    "%252e%252e",
    "a" * 300,
]


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_path_traversal_on_every_id_route(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("do not touch")
    settings = Settings(data_dir=data_dir, policy="retrieve-and-play", encoder=TEST_ENCODER)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        client.put("/v1/tasks/cube", json={"prompt": "p"})
        client.post("/v1/tasks/cube/demos", content=packb(make_demo(6, 32)), headers=MSGPACK)
        before = tree(tmp_path)
        routes = [(m, p) for m, p in all_routes(client.app) if "{task_id}" in p or "{demo_id}" in p]
        assert len(routes) >= 6
        for method, path in routes:
            for name in ("task_id", "demo_id"):
                if "{" + name + "}" not in path:
                    continue
                for value in TRAVERSALS:
                    url = concrete(path.replace("{" + name + "}", value))
                    kwargs: dict[str, Any] = {}
                    if method == "PUT":
                        kwargs = {"json": {"prompt": "p"}}
                    elif method == "POST":
                        kwargs = {"content": packb(make_demo(2, 8)), "headers": MSGPACK}
                    response = client.request(method, url, **kwargs)
                    assert response.status_code in (400, 404, 405, 422), (
                        method,
                        url,
                        response.status_code,
                        response.text,
                    )
        assert tree(tmp_path) == before, "a traversal attempt changed the file system"
        assert (victim / "keep.txt").read_text() == "do not touch"
        assert client.get("/v1/tasks/cube").json()["num_demos"] == 1


# ---- no pickle anywhere -----------------------------------------------------------------

PACKAGES = ("server", "client", "retrieval_store", "model", "sim_client")
PICKLING_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve"}


def pickle_uses(source: str, filename: str) -> list[str]:
    """Where a source file could unpickle: imports, allow_pickle, torch.load, read_pickle."""
    problems = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PICKLING_MODULES:
                    problems.append(f"{where} imports {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            if (node.module or "").split(".")[0] in PICKLING_MODULES:
                problems.append(f"{where} imports from {node.module}")
        elif isinstance(node, ast.Call):
            name = ast.unparse(node.func)
            keywords = {k.arg: k.value for k in node.keywords}
            allow = keywords.get("allow_pickle")
            if allow is not None and not (isinstance(allow, ast.Constant) and allow.value is False):
                problems.append(f"{where} {name}(allow_pickle={ast.unparse(allow)})")
            if name == "torch.load" or name.endswith(".torch.load"):
                weights_only = keywords.get("weights_only")
                if not (isinstance(weights_only, ast.Constant) and weights_only.value is True):
                    problems.append(f"{where} {name}(...) without weights_only=True")
            if name.endswith(("read_pickle", "to_pickle", "pickle.load", "pickle.loads")):
                problems.append(f"{where} calls {name}")
    return problems


def test_pickle_checker_catches_what_it_should() -> None:
    bad = """
import pickle
from joblib import load
import numpy as np, torch, pandas as pd
np.load("x", allow_pickle=True)
np.load("x", allow_pickle=flag)
torch.load("w.pt")
torch.load("w.pt", weights_only=False)
pd.read_pickle("x")
"""
    assert len(pickle_uses(bad, "bad.py")) == 7
    good = """
import numpy as np, torch
np.load("x", allow_pickle=False)
np.load("x")
torch.load("w.pt", weights_only=True)
"""
    assert pickle_uses(good, "good.py") == []


def test_no_pickle_in_project_code() -> None:
    files = [f for package in PACKAGES for f in sorted((REPO_ROOT / package).rglob("*.py"))]
    assert len(files) > 20
    problems = [
        problem
        for path in files
        for problem in pickle_uses(path.read_text(), str(path.relative_to(REPO_ROOT)))
    ]
    assert problems == [], "\n".join(problems)


def test_stored_arrays_load_without_pickle(client: TestClient, settings: Settings) -> None:
    """What the server writes is readable with allow_pickle=False (no object arrays)."""
    client.put("/v1/tasks/cube", json={"prompt": "p"})
    client.post("/v1/tasks/cube/demos", content=packb(make_demo(4, 16)), headers=MSGPACK)
    files = list((settings.data_dir / "tasks").rglob("*.np[yz]"))
    assert {f.name for f in files} == {"demo.npz", "features.npy"}
    for path in files:
        loaded = np.load(path, allow_pickle=False)
        arrays = [loaded[k] for k in loaded.files] if hasattr(loaded, "files") else [loaded]
        assert all(not a.dtype.hasobject for a in arrays)
