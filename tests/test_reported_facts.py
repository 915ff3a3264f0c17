"""What replies and task listings report is what the code does: retrieve-and-play has no
interpolation weight (it replays the neighbour), and the task's index is described as
built (a random-projection sketch re-ranked exactly, or an exhaustive scan)."""

from __future__ import annotations

import numpy as np
from conftest import make_demo, observation_from
from fastapi.testclient import TestClient

from client import schema
from client.wire import packb, unpackb
from retrieval_store.index import SKETCH_DIM
from server.app import create_app
from server.settings import Settings

MSGPACK = {"content-type": "application/msgpack"}


def _teach(client: TestClient, steps: int) -> None:
    assert client.put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
    body = packb(make_demo(steps=steps, size=32))
    assert client.post("/v1/tasks/t/demos", content=body, headers=MSGPACK).status_code == 201


def test_retrieve_and_play_reports_no_interpolation_weight(client: TestClient) -> None:
    _teach(client, steps=6)
    obs = observation_from(make_demo(steps=6, size=32), 2)
    reply = client.post(
        "/v1/tasks/t/infer",
        content=packb(obs),
        headers={**MSGPACK, "accept": MSGPACK["content-type"]},
    )
    assert reply.status_code == 200, reply.text
    result = unpackb(reply.content)
    assert "interpolation_weight" not in result
    assert np.asarray(result["actions"]).shape[0] == 15


def test_the_task_json_describes_the_index_it_built(client: TestClient) -> None:
    _teach(client, steps=6)
    index = client.get("/v1/tasks/t").json()["index"]
    assert index == {"type": "exhaustive", "dim": index["dim"], "rows": 6}
    _teach(client, steps=60)  # past the candidates: sketched
    index = client.get("/v1/tasks/t").json()["index"]
    assert index["type"] == "sketch+rerank" and index["sketch_dim"] == SKETCH_DIM
    assert index["rows"] == 66 and index["dim"] > 2 * SKETCH_DIM


def test_a_server_told_to_index_no_finished_steps_leaves_them_out(settings: Settings) -> None:
    demo = make_demo(steps=10, size=32)
    demo[schema.ACTIONS][:, schema.GRIPPER_INDEX] = [0, 0, 1, 1, 1, 0, 0, 0, 0, 0]  # opens at 5
    with TestClient(create_app(settings.model_copy(update={"index_finished_steps": False}))) as c:
        assert c.put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
        reply = c.post("/v1/tasks/t/demos", content=packb(demo), headers=MSGPACK)
        assert reply.status_code == 201, reply.text
        assert c.get("/v1/tasks/t").json()["index"]["rows"] == 6
        assert c.get("/v1/info").json()["index_finished_steps"] is False
