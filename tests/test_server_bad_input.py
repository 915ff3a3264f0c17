"""Every kind of bad input gets a clear 4xx or text frame; the server stays up; data intact."""

from __future__ import annotations

import hashlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse

from client import schema
from client.wire import packb, unpackb
from server.app import create_app
from server.settings import Settings

MSGPACK = {"content-type": "application/msgpack"}


def tree_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        digest.update(str(path.relative_to(root)).encode())
        if path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


@pytest.fixture
def demo() -> dict:
    return make_demo(steps=8, seed=1)


@pytest.fixture
def taught(client: TestClient, demo: dict) -> TestClient:
    client.put("/v1/tasks/cube", json={"prompt": "pick up the cube"})
    response = client.post("/v1/tasks/cube/demos", content=packb(demo), headers=MSGPACK)
    assert response.status_code == 201
    return client


def good_obs(demo: dict) -> dict:
    return observation_from(demo, 2)


def bad_observations(demo: dict) -> list[tuple[str, dict, str]]:
    """(case, observation, a phrase the error must contain)."""
    cases = []
    obs = good_obs(demo)
    del obs[schema.WRIST_IMAGE]
    cases.append(("missing key", obs, "missing key 'observation/wrist_image'"))
    for name, state, phrase in [
        ("state shape", np.zeros(7, np.float32), "shape (8,)"),
        ("state NaN", np.full(8, np.nan, np.float32), "NaN"),
        ("state dtype", np.array(["a"] * 8), "numeric"),
        ("state not array", "fast", "numeric"),
    ]:
        obs = good_obs(demo)
        obs[schema.STATE] = state
        cases.append((name, obs, phrase))
    for name, image, phrase in [
        ("image channels", np.zeros((48, 48, 4), np.uint8), "(H, W, 3)"),
        ("image grey", np.zeros((48, 48), np.uint8), "(H, W, 3)"),
        ("image float", np.zeros((48, 48, 3), np.float32), "uint8"),
        ("image tiny", np.zeros((2, 2, 3), np.uint8), "between 8 and"),
    ]:
        obs = good_obs(demo)
        obs[schema.TOP_IMAGE] = image
        cases.append((name, obs, phrase))
    cases.append(("no known keys", {"foo": 1}, "cannot tell which keys"))
    obs = good_obs(demo)
    obs["task"] = "no-such-task"
    cases.append(("conflicting task key", obs, "task 'no-such-task' differs"))
    return cases


def test_bad_observations_over_http(taught: TestClient, demo: dict, settings: Settings) -> None:
    before = tree_digest(settings.data_dir)
    for case, obs, phrase in bad_observations(demo):
        response = taught.post("/v1/tasks/cube/infer", content=packb(obs), headers=MSGPACK)
        assert 400 <= response.status_code < 500, case
        assert phrase in response.json()["detail"], (case, response.json())
    for body in (b"\xc1", b"\x93\x01", packb([1, 2])):
        response = taught.post("/v1/tasks/cube/infer", content=body, headers=MSGPACK)
        assert response.status_code in (400, 422), body
    response = taught.post("/v1/tasks/nope/infer", content=packb(good_obs(demo)), headers=MSGPACK)
    assert response.status_code == 404 and "unknown task 'nope'" in response.json()["detail"]
    assert tree_digest(settings.data_dir) == before
    ok = taught.post("/v1/tasks/cube/infer", content=packb(good_obs(demo)), headers=MSGPACK)
    assert ok.status_code == 200


def test_bad_frames_over_websocket_keep_the_connection(taught: TestClient, demo: dict) -> None:
    with taught.websocket_connect("/infer?task=cube") as ws:
        ws.receive_bytes()
        for case, obs, phrase in bad_observations(demo):
            ws.send_bytes(packb(obs))
            assert phrase in ws.receive_text(), case
        ws.send_bytes(b"\xc1\xc1")
        assert "not a valid msgpack message" in ws.receive_text()
        ws.send_bytes(
            msgpack.packb({b"__ndarray__": True, b"data": b"x", b"dtype": "|O", b"shape": [1]})
        )
        assert "not allowed" in ws.receive_text()
        ws.send_text("hello")
        assert "binary msgpack" in ws.receive_text()
        ws.send_bytes(packb(good_obs(demo)))  # the same connection still serves
        assert unpackb(ws.receive_bytes())["actions"].shape == (15, 8)


def test_unknown_task_key_on_the_root_socket(taught: TestClient, demo: dict) -> None:
    with taught.websocket_connect("/") as ws:
        ws.receive_bytes()
        obs = good_obs(demo)
        obs["task"] = "no-such-task"
        ws.send_bytes(packb(obs))
        assert "unknown task 'no-such-task'" in ws.receive_text()
        ws.send_bytes(packb(good_obs(demo)))
        assert "no task selected" in ws.receive_text()
        obs["task"] = "cube"
        ws.send_bytes(packb(obs))
        assert unpackb(ws.receive_bytes())["task"] == "cube"


def test_unknown_task_in_url_refuses_the_handshake(taught: TestClient) -> None:
    with (
        pytest.raises(WebSocketDenialResponse) as refused,
        taught.websocket_connect("/infer?task=missing"),
    ):
        pass
    assert refused.value.status_code == 404
    assert "unknown task 'missing'" in refused.value.json()["detail"]


def test_oversized_messages(tmp_path: Path, demo: dict) -> None:
    settings = Settings(
        data_dir=tmp_path,
        policy="retrieve-and-play",
        encoder=TEST_ENCODER,
        max_message_bytes=20_000,
        max_demo_bytes=50_000,
    )
    with TestClient(create_app(settings)) as client:
        client.put("/v1/tasks/cube", json={"prompt": "p"})
        big_obs = good_obs(demo)
        big_obs[schema.TOP_IMAGE] = np.zeros((200, 200, 3), np.uint8)
        response = client.post("/v1/tasks/cube/infer", content=packb(big_obs), headers=MSGPACK)
        assert response.status_code == 413 and "limit" in response.json()["detail"]
        with client.websocket_connect("/infer?task=cube") as ws:
            ws.receive_bytes()
            ws.send_bytes(packb(big_obs))
            assert "limit is 20000" in ws.receive_text()
        big_demo = make_demo(steps=30, size=64)
        response = client.post("/v1/tasks/cube/demos", content=packb(big_demo), headers=MSGPACK)
        assert response.status_code == 413
        assert client.get("/v1/tasks/cube").json()["num_demos"] == 0


def bad_demos(demo: dict) -> list[tuple[str, dict, str]]:
    cases = []
    mismatched = dict(demo)
    mismatched[schema.STATE] = demo[schema.STATE][:-1]
    cases.append(("T mismatch", mismatched, "steps"))
    empty = {key: value[:0] for key, value in demo.items()}
    cases.append(("T = 0", empty, "T = 0"))
    floats = dict(demo)
    floats[schema.SIDE_IMAGE] = demo[schema.SIDE_IMAGE].astype(np.float32)
    cases.append(("float images", floats, "uint8"))
    missing = dict(demo)
    del missing[schema.ACTIONS]
    cases.append(("missing actions", missing, "missing"))
    nan = dict(demo)
    nan[schema.ACTIONS] = np.full_like(demo[schema.ACTIONS], np.nan)
    cases.append(("NaN actions", nan, "NaN"))
    wide = dict(demo)
    wide[schema.ACTIONS] = np.zeros((len(demo[schema.ACTIONS]), 7), np.float32)
    cases.append(("action dim", wide, "(T, 8)"))
    return cases


def test_bad_demos_leave_stored_data_untouched(
    taught: TestClient, demo: dict, settings: Settings
) -> None:
    before = tree_digest(settings.data_dir)
    for case, bad, phrase in bad_demos(demo):
        response = taught.post("/v1/tasks/cube/demos", content=packb(bad), headers=MSGPACK)
        assert response.status_code == 422, case
        assert phrase in response.json()["detail"], (case, response.json())
    for body, content_type in [
        (b"PKnot a zip", "application/x-npz"),
        (b"\xc1", "application/msgpack"),
        (b"{}", "application/json"),
    ]:
        response = taught.post(
            "/v1/tasks/cube/demos", content=body, headers={"content-type": content_type}
        )
        assert response.status_code == 422, content_type
    response = taught.post("/v1/tasks/ghost/demos", content=packb(demo), headers=MSGPACK)
    assert response.status_code == 404
    assert tree_digest(settings.data_dir) == before
    assert taught.get("/v1/tasks/cube").json()["num_demos"] == 1


def test_npz_with_object_arrays_is_refused(taught: TestClient, demo: dict, tmp_path) -> None:
    path = tmp_path / "evil.npz"
    np.savez(path, **demo, prompt=np.array([{"x": 1}], dtype=object))
    response = taught.post(
        "/v1/tasks/cube/demos",
        content=path.read_bytes(),
        headers={"content-type": "application/x-npz"},
    )
    assert response.status_code == 422 and "object" in response.json()["detail"]


@pytest.mark.parametrize(
    "task_id", ["..", "UPPER", "has space", "a" * 65, "-lead", "dot%2F..", "cube%0A"]
)
def test_invalid_task_ids(client: TestClient, task_id: str, settings: Settings) -> None:
    response = client.put(f"/v1/tasks/{task_id}", json={"prompt": "p"})
    assert response.status_code in (400, 404, 422), response.text
    assert not any(p.name != "tasks" for p in settings.data_dir.iterdir())
    assert list((settings.data_dir / "tasks").iterdir()) == []


def test_path_characters_do_not_escape(client: TestClient, settings: Settings) -> None:
    response = client.put("/v1/tasks/..%2F..%2Fetc", json={"prompt": "p"})
    assert response.status_code in (400, 404, 422)
    assert "invalid task id" in response.json()["detail"] or response.status_code in (400, 404)
    assert sorted(p.name for p in settings.data_dir.iterdir()) == ["tasks"]


def test_api_keys(tmp_path: Path, demo: dict) -> None:
    settings = Settings(
        data_dir=tmp_path, policy="retrieve-and-play", encoder=TEST_ENCODER, api_keys="k1, k2"
    )
    good = {"authorization": "Api-Key k2"}
    with TestClient(create_app(settings)) as client:
        for headers in ({}, {"authorization": "Api-Key wrong"}, {"authorization": "Bearer k1"}):
            response = client.get("/v1/tasks", headers=headers)
            assert response.status_code == 401 and "Api-Key" in response.json()["detail"]
            with (
                pytest.raises(WebSocketDenialResponse) as refused,
                client.websocket_connect("/infer", headers=headers),
            ):
                pass
            assert refused.value.status_code == 401
        assert client.get("/healthz").status_code == 200
        assert client.put("/v1/tasks/cube", json={"prompt": "p"}, headers=good).status_code == 200
        with client.websocket_connect("/infer?task=cube", headers=good) as ws:
            assert unpackb(ws.receive_bytes())["auth"] is True
