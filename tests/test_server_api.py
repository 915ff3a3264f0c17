"""The serving core end to end through FastAPI's TestClient."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi.testclient import TestClient

from client import schema
from client.wire import packb, unpackb
from server.app import create_app
from server.settings import Settings

MSGPACK = {"content-type": "application/msgpack"}
PROMPT = "pick up the red cube"


def upload(client: TestClient, task: str, demo: dict) -> dict:
    response = client.post(f"/v1/tasks/{task}/demos", content=packb(demo), headers=MSGPACK)
    assert response.status_code == 201, response.text
    return response.json()


@pytest.fixture
def demos() -> list[dict]:
    return [make_demo(steps=10, seed=seed) for seed in range(20)]


@pytest.fixture
def taught(client: TestClient, demos: list[dict]) -> TestClient:
    assert client.put("/v1/tasks/pick-cube", json={"prompt": PROMPT}).status_code == 200
    for demo in demos:
        upload(client, "pick-cube", demo)
    return client


def infer_http(client: TestClient, task: str, obs: dict) -> dict:
    response = client.post(f"/v1/tasks/{task}/infer", content=packb(obs), headers=MSGPACK)
    assert response.status_code == 200, response.text
    return unpackb(response.content)


def test_teach_and_infer_over_http_and_websocket(taught: TestClient, demos: list[dict]) -> None:
    task = taught.get("/v1/tasks/pick-cube").json()
    assert task["num_demos"] == 20 and task["num_steps"] == 200
    assert task["index"]["rows"] == 200

    demo_ids = [d["demo_id"] for d in taught.get("/v1/tasks/pick-cube/demos").json()["demos"]]
    assert demo_ids == [f"demo-{n:06d}" for n in range(1, 21)]

    # A query equal to a stored step retrieves that very step and plays its chunk back.
    reply = infer_http(taught, "pick-cube", observation_from(demos[7], 4))
    assert reply["neighbours"][0]["demo_id"] == demo_ids[7]
    assert reply["neighbours"][0]["step"] == 4
    np.testing.assert_allclose(reply["actions"], _chunk(demos[7], 4))
    distances = [n["distance"] for n in reply["neighbours"]]
    assert distances == sorted(distances) and len(distances) == 4

    with taught.websocket_connect("/infer?task=pick-cube") as ws:
        metadata = unpackb(ws.receive_bytes())
        assert metadata["policy"] == "retrieve-and-play" and metadata["horizon"] == 15
        for step in (0, 9):
            ws.send_bytes(packb(observation_from(demos[3], step)))
            result = unpackb(ws.receive_bytes())
            assert result["actions"].shape == (15, 8) and result["actions"].dtype == np.float32
            np.testing.assert_allclose(result["actions"], _chunk(demos[3], step))
            assert {"infer_ms", "retrieval_ms"} <= set(result["server_timing"])
        assert "prev_total_ms" in result["server_timing"]


def _chunk(demo: dict, step: int) -> np.ndarray:
    """RICL's padding: zero joint velocity past the end, last gripper value held."""
    actions = demo[schema.ACTIONS]
    chunk = np.zeros((15, 8), dtype=np.float32)
    tail = actions[step : step + 15]
    chunk[: len(tail)] = tail
    chunk[len(tail) :, 7] = actions[-1, 7]
    return chunk


def test_restart_reloads_every_task(settings: Settings, demos: list[dict]) -> None:
    with TestClient(create_app(settings)) as first:
        first.put("/v1/tasks/pick-cube", json={"prompt": PROMPT})
        first.put("/v1/tasks/open-drawer", json={"prompt": "open the drawer"})
        for demo in demos[:5]:
            upload(first, "pick-cube", demo)
        upload(first, "open-drawer", demos[5])
        before = infer_http(first, "pick-cube", observation_from(demos[2], 6))
    with TestClient(create_app(settings)) as second:
        tasks = {t["task_id"]: t["num_demos"] for t in second.get("/v1/tasks").json()["tasks"]}
        assert tasks == {"open-drawer": 1, "pick-cube": 5}
        after = infer_http(second, "pick-cube", observation_from(demos[2], 6))
        np.testing.assert_array_equal(before["actions"], after["actions"])
        assert before["neighbours"] == after["neighbours"]


def test_task_chosen_by_prompt_or_task_key(taught: TestClient, demos: list[dict]) -> None:
    taught.put("/v1/tasks/other", json={"prompt": "wave"})
    with taught.websocket_connect("/") as ws:
        ws.receive_bytes()
        ws.send_bytes(packb(observation_from(demos[0], 1, prompt="Pick up the red cube.")))
        assert unpackb(ws.receive_bytes())["task"] == "pick-cube"
        obs = observation_from(demos[0], 1)
        obs["task"] = "pick-cube"
        ws.send_bytes(packb(obs))
        assert unpackb(ws.receive_bytes())["task"] == "pick-cube"
        ws.send_bytes(packb(observation_from(demos[0], 1, prompt="juggle")))
        message = ws.receive_text()
        assert "no task selected" in message and "pick-cube" in message


def test_droid_and_ricl_keys(taught: TestClient, demos: list[dict]) -> None:
    demo = demos[4]
    droid = {
        "observation/exterior_image_1_left": demo[schema.TOP_IMAGE][2],
        "observation/exterior_image_2_left": demo[schema.SIDE_IMAGE][2],
        "observation/wrist_image_left": demo[schema.WRIST_IMAGE][2],
        "observation/joint_position": demo[schema.STATE][2][:7].astype(np.float64),
        "observation/gripper_position": demo[schema.STATE][2][7:],
        "prompt": PROMPT,
    }
    reply = infer_http(taught, "pick-cube", droid)
    assert reply["neighbours"][0]["step"] == 2 and "query_actions" not in reply
    ricl = {
        "query_top_image": demo[schema.TOP_IMAGE][2],
        "query_right_image": demo[schema.SIDE_IMAGE][2],
        "query_wrist_image": demo[schema.WRIST_IMAGE][2],
        "query_state": demo[schema.STATE][2],
        "query_prompt": PROMPT,
    }
    reply = infer_http(taught, "pick-cube", ricl)
    np.testing.assert_array_equal(reply["query_actions"], reply["actions"])
    # openpi's DROID client may send only one exterior camera: served, with a warning.
    del droid["observation/exterior_image_2_left"]
    reply = infer_http(taught, "pick-cube", droid)
    assert "side camera" in reply["warnings"][0]


def test_images_of_any_size_are_resized(taught: TestClient, demos: list[dict]) -> None:
    obs = observation_from(demos[1], 3)
    obs[schema.TOP_IMAGE] = np.zeros((480, 640, 3), dtype=np.uint8)
    reply = infer_http(taught, "pick-cube", obs)
    assert reply["actions"].shape == (15, 8)


def test_delete_demo_and_task(taught: TestClient, demos: list[dict]) -> None:
    assert taught.delete("/v1/tasks/pick-cube/demos/demo-000008").status_code == 200
    reply = infer_http(taught, "pick-cube", observation_from(demos[7], 4))
    assert all(n["demo_id"] != "demo-000008" for n in reply["neighbours"])
    assert taught.get("/v1/tasks/pick-cube").json()["num_demos"] == 19
    assert taught.delete("/v1/tasks/pick-cube/demos/demo-000008").status_code == 404
    assert taught.delete("/v1/tasks/pick-cube").status_code == 200
    assert taught.get("/v1/tasks/pick-cube").status_code == 404
    assert taught.get("/v1/tasks").json()["tasks"] == []


def test_npz_upload(client: TestClient, tmp_path) -> None:
    client.put("/v1/tasks/npz-task", json={"prompt": "stack"})
    path = tmp_path / "demo.npz"
    np.savez(path, **make_demo(steps=6))
    response = client.post(
        "/v1/tasks/npz-task/demos",
        content=path.read_bytes(),
        headers={"content-type": "application/x-npz"},
    )
    assert response.status_code == 201 and response.json()["steps"] == 6


def test_healthz_metrics_and_openapi(taught: TestClient) -> None:
    assert taught.get("/healthz").text == "OK\n"
    metrics = taught.get("/metrics").text
    assert "ricl_tasks 1.0" in metrics and "ricl_demos 20.0" in metrics
    assert 'ricl_requests_total{route="POST /v1/tasks/{task_id}/demos",status="201"} 20.0' in (
        metrics
    )
    paths = taught.get("/openapi.json").json()["paths"]
    assert {"/v1/info", "/v1/tasks/{task_id}", "/v1/tasks/{task_id}/demos"} <= set(paths)


def test_task_changes_while_a_robot_is_connected(taught: TestClient, demos: list[dict]) -> None:
    """Queries see the old or the new buffer; a deleted task is refused cleanly."""
    with taught.websocket_connect("/infer?task=pick-cube") as ws:
        ws.receive_bytes()
        ws.send_bytes(packb(observation_from(demos[0], 0)))
        assert unpackb(ws.receive_bytes())["neighbours"][0]["demo_id"] == "demo-000001"
        upload(taught, "pick-cube", make_demo(steps=10, seed=99))  # a new demo, mid-session
        extra = make_demo(steps=10, seed=99)
        ws.send_bytes(packb(observation_from(extra, 5)))
        assert unpackb(ws.receive_bytes())["neighbours"][0]["demo_id"] == "demo-000021"
        assert taught.delete("/v1/tasks/pick-cube").status_code == 200
        ws.send_bytes(packb(observation_from(demos[0], 0)))
        assert "unknown task 'pick-cube'" in ws.receive_text()


@contextlib.contextmanager
def replaying_server(tmp_path: Path, encoder: str, demos: list[dict]) -> Iterator[TestClient]:
    """A retrieve-and-play server on ``encoder`` with ``demos`` uploaded to pick-cube."""
    settings = Settings(data_dir=tmp_path / "data", policy="retrieve-and-play", encoder=encoder)
    with TestClient(create_app(settings)) as client:
        assert client.put("/v1/tasks/pick-cube", json={"prompt": PROMPT}).status_code == 200
        for demo in demos:
            upload(client, "pick-cube", demo)
        yield client


def test_a_server_retrieving_by_the_wrist_camera_finds_the_step_whose_wrist_view_matches(
    tmp_path: Path,
) -> None:
    """RICL_ENCODER=...@SIZE/wrist: uploads embed the wrist frames and a query is matched by
    its wrist image, whatever its top image shows (and the reply says which encoder)."""
    demos = [make_demo(steps=6, seed=seed) for seed in range(3)]
    with replaying_server(tmp_path, f"{TEST_ENCODER}/wrist", demos) as client:
        assert client.get("/v1/info").json()["encoder"].endswith("/wrist")
        query = observation_from(demos[2], 3)
        query[schema.TOP_IMAGE] = observation_from(demos[0], 0)[schema.TOP_IMAGE]
        nearest = infer_http(client, "pick-cube", query)["neighbours"][0]
    assert (nearest["demo_id"], nearest["step"]) == ("demo-000003", 3)
    assert nearest["distance"] == pytest.approx(0.0, abs=0.05)


def test_a_server_retrieving_by_a_composite_encoder_matches_every_camera_it_names(
    tmp_path: Path,
) -> None:
    """RICL_ENCODER=A/wrist+B*W: uploads and queries are embedded from the wrist and the top
    frames together, so a query matches a stored step only where both views do; the side
    camera, which it does not name, does not count."""
    demos = [make_demo(steps=6, seed=seed) for seed in range(3)]
    spec = f"{TEST_ENCODER}/wrist+thumbnail@64/pool8x8*60"
    with replaying_server(tmp_path, spec, demos) as client:
        assert client.get("/v1/info").json()["encoder"] == spec.replace("/wrist", "/pool2x2/wrist")
        query = observation_from(demos[2], 3)
        query[schema.SIDE_IMAGE] = observation_from(demos[0], 0)[schema.SIDE_IMAGE]
        same = infer_http(client, "pick-cube", query)["neighbours"][0]
        query[schema.TOP_IMAGE] = observation_from(demos[0], 0)[schema.TOP_IMAGE]
        other_top = infer_http(client, "pick-cube", query)["neighbours"][0]
    assert (same["demo_id"], same["step"]) == ("demo-000003", 3)
    assert same["distance"] < 0.25  # float16 features: not exactly 0
    assert other_top["distance"] > 2.0, other_top  # the top view no longer matches
