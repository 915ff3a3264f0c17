"""checkpoints/ricl-default: what `uvicorn server.app:app` serves with no settings."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import observation_from
from fastapi.testclient import TestClient

from client import schema
from client.wire import packb, unpackb
from retrieval_store.demo import unfinished_steps
from server.app import create_app
from server.settings import SHIPPED_CHECKPOINT, Settings
from sim_client import tasks as task_lib
from sim_client.episode import make_env, run_expert_episode

MSGPACK = {"content-type": "application/msgpack"}
TASK = task_lib.get_task("put-pink-egg-in-bowl")  # held out: never seen in priming


@pytest.fixture(autouse=True)
def no_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("RICL_CHECKPOINT", "RICL_POLICY", "RICL_ENCODER", "RICL_API_KEYS"):
        monkeypatch.delenv(name, raising=False)


def test_no_settings_means_the_shipped_ricl_checkpoint() -> None:
    settings = Settings()
    assert settings.resolved_checkpoint() == SHIPPED_CHECKPOINT
    assert settings.resolved_policy() == "ricl"
    size = sum(f.stat().st_size for f in SHIPPED_CHECKPOINT.rglob("*") if f.is_file())
    assert size <= 25 * 2**20, f"shipped checkpoint is {size / 2**20:.1f} MB (budget 25 MB)"


@pytest.fixture(scope="module")
def expert_demo() -> dict[str, np.ndarray]:
    env = make_env(TASK)
    result = run_expert_episode(env, TASK, seed=0, episode=0)
    env.close()
    assert result.success
    return result.demo()


@pytest.fixture
def default_server(tmp_path: Path, one_torch_thread: None) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"))) as client:
        yield client


def test_shipped_ricl_serves_a_new_task_from_one_uploaded_demo(
    default_server: TestClient, expert_demo: dict[str, np.ndarray]
) -> None:
    info = default_server.get("/v1/info").json()
    assert info["policy"] == "ricl" and info["num_neighbours"] == 4
    assert info["checkpoint"] and info["encoder"] == "efficientnet-lite0@160/pool2x2/wrist"
    assert info["model"]["context_gate"] is True  # the base's chunk where demos do not fit
    assert default_server.put(f"/v1/tasks/{TASK.name}", json={"prompt": TASK.prompt}).is_success
    demo = {k: expert_demo[k] for k in schema.DEMO_KEYS}
    upload = default_server.post(
        f"/v1/tasks/{TASK.name}/demos", content=packb(demo), headers=MSGPACK
    )
    assert upload.status_code == 201, upload.text

    step = 20
    obs = observation_from(expert_demo, step, TASK.prompt)
    response = default_server.post(
        f"/v1/tasks/{TASK.name}/infer", content=packb(obs), headers=MSGPACK
    )
    assert response.status_code == 200, response.text
    reply = unpackb(response.content)
    # The query is a stored step: distance ~0 (stored features are float16). The shipped
    # RICL-VLA serves its relative chunk head without the interpolation layer (weight 0):
    # it mixes the neighbours' chunks and corrects them by how the query differs from each,
    # and here it differs from the nearest in nothing, so the chunk is that step's, closely.
    assert reply["neighbours"][0]["step"] == step and reply["neighbours"][0]["distance"] < 0.1
    assert reply["interpolation_weight"] == 0.0
    assert reply["decode_ok"] is True
    # a held-out task taught by its own demo: the context gate follows them (model.gate)
    assert reply["context_gate"] > 0.5
    actions = np.asarray(reply["actions"])
    expected = expert_demo[schema.ACTIONS][step : step + schema.HORIZON]
    assert actions.shape == (schema.HORIZON, schema.ACTION_DIM)
    error = np.abs(actions - expected).mean()
    later = expert_demo[schema.ACTIONS][step + 8 : step + 8 + schema.HORIZON]
    # measured: 0.036 mean (0.23 max) against 0.16 from the same demo's chunk 8 steps on
    assert error < 0.05 and np.abs(actions - expected).max() < 0.3
    assert error < 0.5 * np.abs(actions - later).mean()


def test_the_shipped_index_leaves_out_a_demos_finished_steps(
    default_server: TestClient, expert_demo: dict[str, np.ndarray]
) -> None:
    """After the demo's last release the hand rises away from the egg it set down; a query
    there gets the nearest step from before (the shipped checkpoint's serve_index_finished)."""
    assert default_server.get("/v1/info").json()["index_finished_steps"] is False
    assert default_server.put(f"/v1/tasks/{TASK.name}", json={"prompt": TASK.prompt}).is_success
    demo = {k: expert_demo[k] for k in schema.DEMO_KEYS}
    upload = default_server.post(
        f"/v1/tasks/{TASK.name}/demos", content=packb(demo), headers=MSGPACK
    )
    assert upload.status_code == 201, upload.text
    indexed = unfinished_steps(expert_demo[schema.ACTIONS])
    steps = len(expert_demo[schema.ACTIONS])
    assert default_server.get(f"/v1/tasks/{TASK.name}").json()["index"]["rows"] == indexed
    assert steps - indexed >= 10  # the release's slow opening, the lift away, the hold
    obs = observation_from(expert_demo, steps - 1, TASK.prompt)
    response = default_server.post(
        f"/v1/tasks/{TASK.name}/infer", content=packb(obs), headers=MSGPACK
    )
    assert response.status_code == 200, response.text
    assert all(n["step"] < indexed for n in unpackb(response.content)["neighbours"])
