"""The client against the real server: uvicorn on 127.0.0.1 in a thread, retrieve-and-play.

The openpi-client package (installed --no-deps) is exercised too, when present: the
server must work with it unchanged.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

uvicorn = pytest.importorskip("uvicorn")
server_app = pytest.importorskip("server.app")
server_settings = pytest.importorskip("server.settings")

from client import cli, schema  # noqa: E402
from client.chunking import ChunkExecutor  # noqa: E402
from client.demos import observation_at, save_demo, write_task_file  # noqa: E402
from client.errors import ServerError  # noqa: E402
from client.rest import RestClient  # noqa: E402
from client.websocket_policy import WebsocketPolicy  # noqa: E402

TEST_ENCODER = "efficientnet-lite0@64"  # as tests/conftest.py: the real encoder, small input
API_KEY = "robot-key"


def demo(steps: int = 20, size: int = 64, seed: int = 0) -> dict:
    """Frames that change step to step, and a gripper that closes half way."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (3, size, size, 3), dtype=np.uint8)
    ramp = np.linspace(0, 120, steps).astype(np.uint8)[:, None, None, None]
    actions = rng.uniform(-0.5, 0.5, (steps, 8)).astype(np.float32)
    actions[:, 7] = (np.arange(steps) >= steps // 2).astype(np.float32)
    return {
        **{key: base[i][None] // 2 + ramp for i, key in enumerate(schema.IMAGE_KEYS)},
        schema.STATE: rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        schema.ACTIONS: actions,
    }


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    settings = server_settings.Settings(
        data_dir=tmp_path_factory.mktemp("data"),
        policy="retrieve-and-play",
        encoder=TEST_ENCODER,
        api_keys=API_KEY,
    )
    port = _free_port()
    config = uvicorn.Config(
        server_app.create_app(settings), host="127.0.0.1", port=port, log_level="warning"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("the server did not start")
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture(scope="module")
def task(server_url: str) -> str:
    """A task with two 20-step demos, uploaded through the REST client."""
    with RestClient(server_url, API_KEY) as rest:
        rest.put_task("stack-cubes", "stack the cubes")
        results = rest.upload_demos("stack-cubes", [demo(seed=0), demo(seed=1)], progress=False)
    assert [r["steps"] for r in results] == [20, 20]
    return "stack-cubes"


def test_rest_round_trip(server_url: str, task: str, tmp_path: Path) -> None:
    with RestClient(server_url, API_KEY) as rest:
        assert rest.healthz()
        info = rest.info()
        assert isinstance(info, dict) and info
        shown = rest.get_task(task)
        assert shown["prompt"] == "stack the cubes" and shown["num_demos"] == 2
        demos = rest.list_demos(task)
        assert [d["steps"] for d in demos] == [20, 20]
        path = save_demo(tmp_path / "demo_0000.npz", demo(steps=8, seed=5))
        added = rest.upload_demo(task, path)  # the npz path: raw bytes, application/x-npz
        assert added["steps"] == 8
        rest.delete_demo(task, added["demo_id"])
        assert len(rest.list_demos(task)) == 2
        result = rest.infer(task, observation_at(demo(seed=0), 3))
        assert result["actions"].shape == (15, 8)
        with pytest.raises(ServerError) as missing:
            rest.get_task("no-such-task")
        assert missing.value.status == 404 and missing.value.detail


def test_rest_needs_the_key(server_url: str) -> None:
    with RestClient(server_url) as rest, pytest.raises(ServerError) as error:
        rest.list_tasks()
    assert error.value.status in (401, 403)


def test_retrieve_and_play_returns_the_demo_chunk(server_url: str, task: str) -> None:
    source = demo(seed=1)
    with WebsocketPolicy(f"{server_url}/infer?task={task}", api_key=API_KEY) as policy:
        assert policy.metadata
        result = policy.infer(observation_at(source, 4))
        assert result["actions"].shape == (15, 8)
        assert result["actions"].dtype == np.float32
        assert "server_timing" in result
        # A query identical to a stored step gets that step's chunk back (1-NN).
        np.testing.assert_allclose(result["actions"][:10], source[schema.ACTIONS][4:14], atol=1e-5)


def test_bad_observation_gets_server_error_and_connection_stays(server_url: str, task: str) -> None:
    with WebsocketPolicy(server_url, api_key=API_KEY, task=task) as policy:
        obs = observation_at(demo(), 0)
        obs[schema.STATE] = obs[schema.STATE][:7]
        with pytest.raises(ServerError) as error:
            policy.infer(obs)
        assert "state" in error.value.detail
        assert policy.infer(observation_at(demo(), 1))["actions"].shape == (15, 8)
        assert policy.reconnects == 0


def test_websocket_wrong_key_refused(server_url: str, task: str) -> None:
    with pytest.raises(ServerError) as error:
        WebsocketPolicy(server_url, api_key="wrong", task=task, connect_retries=0)
    assert error.value.status == 401 and "API key" in error.value.detail


def test_chunk_executor_closed_loop(server_url: str, task: str) -> None:
    source = demo(seed=0)
    with WebsocketPolicy(server_url, api_key=API_KEY, task=task) as policy:
        executor = ChunkExecutor(policy)
        actions = [executor.act(observation_at(source, step)) for step in range(20)]
    assert all(a.shape == (8,) and np.all(np.abs(a) <= 1) for a in actions)
    assert all(a[7] in (0.0, 1.0) for a in actions)
    # The demo's gripper closes at step 10: chunks from step 0 end closed -> 8 per chunk.
    assert executor.grasped
    assert executor.num_queries < 20 / 3


def test_openpi_client_works_unchanged(server_url: str, task: str) -> None:
    websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
    policy = websocket_client_policy.WebsocketClientPolicy(
        f"ws://{server_url.removeprefix('http://')}/infer?task={task}", api_key=API_KEY
    )
    try:
        result = policy.infer(observation_at(demo(), 2))
    finally:
        policy._ws.close()
    assert result["actions"].shape == (15, 8)
    assert policy.get_server_metadata()


def test_cli_upload_against_the_server(server_url: str, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    task_dir = tmp_path / "open-drawer"
    write_task_file(task_dir, "open-drawer", "open the drawer")
    for i in range(2):
        save_demo(task_dir / f"demo_{i:04d}.npz", demo(steps=10, seed=10 + i))
    base = ["--server", server_url, "--api-key", API_KEY]
    assert cli.main([*base, "upload", "--task", "open-drawer", str(task_dir), "--no-progress"]) == 0
    assert "uploaded 2 demo(s), 20 steps" in capsys.readouterr().out
    assert cli.main([*base, "tasks"]) == 0
    assert "open-drawer" in capsys.readouterr().out
    npz = str(task_dir / "demo_0000.npz")
    assert cli.main([*base, "infer", "--task", "open-drawer", "--npz", npz, "--step", "3"]) == 0
    assert '"actions"' in capsys.readouterr().out
    assert cli.main([*base, "task", "delete", "open-drawer"]) == 0
    assert cli.main([*base, "task", "show", "open-drawer"]) == 1
