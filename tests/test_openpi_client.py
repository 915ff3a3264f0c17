"""The PyPI openpi-client, unchanged, drives the server over real uvicorn on loopback."""

from __future__ import annotations

import numpy as np
import pytest
from bench_serving import droid_observation
from conftest import make_demo
from live_server import running_server
from openpi_client import action_chunk_broker, websocket_client_policy

from client import schema
from client.wire import packb
from server.settings import Settings

PROMPT = "put the cube in the bowl"  # what openpi's DROID example sends as its prompt


def test_openpi_websocket_client_and_chunk_broker(settings: Settings) -> None:
    import httpx

    demos = [make_demo(steps=10, seed=s) for s in range(3)]
    with running_server(settings) as url:
        httpx.put(f"{url}/v1/tasks/cube-bowl", json={"prompt": PROMPT})
        for demo in demos:
            response = httpx.post(
                f"{url}/v1/tasks/cube-bowl/demos",
                content=packb(demo),
                headers={"content-type": "application/msgpack"},
            )
            assert response.status_code == 201
        host, port = url.removeprefix("http://").split(":")
        # No path, no task: the task is found from the prompt.
        policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
        assert policy.get_server_metadata()["action_dim"] == 8
        result = policy.infer(droid_observation(demos[1], 2, PROMPT))
        assert result["actions"].shape == (15, 8)
        assert result["neighbours"][0]["step"] == 2

        broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=15)
        first = broker.infer(droid_observation(demos[2], 0, PROMPT))
        assert first["actions"].shape == (8,)
        np.testing.assert_allclose(first["actions"], demos[2][schema.ACTIONS][0])
        second = broker.infer(droid_observation(demos[2], 1, PROMPT))  # served from the same chunk
        np.testing.assert_allclose(second["actions"], demos[2][schema.ACTIONS][1])

        with pytest.raises(RuntimeError, match="shape"):
            bad = droid_observation(demos[0], 0, PROMPT)
            bad["observation/joint_position"] = np.zeros(3)
            policy.infer(bad)
        assert policy.infer(droid_observation(demos[0], 3, PROMPT))["actions"].shape == (15, 8)

        keyed = websocket_client_policy.WebsocketClientPolicy(
            f"ws://{host}:{port}/infer?task=cube-bowl"
        )
        assert keyed.get_server_metadata()["task"] == "cube-bowl"
