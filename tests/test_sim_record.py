"""`sim_client.run --record DIR --promote-successes`: every episode written as a demo with its
outcome, the successful ones uploaded to the task (the in-process app) as they end.

A still policy drives the real sim for a few steps; which episodes "succeed" is decided by
a stub progress, so the test needs no policy that can do the task."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import served_by
from fastapi.testclient import TestClient

from client import schema
from client.demos import load_demo
from client.recorder import read_outcome
from client.rest import RestClient
from sim_client import run
from sim_client import tasks as task_lib

TASK = task_lib.get_task("put-red-block-in-bowl")
MAX_STEPS = 8


class StillPolicy:
    def infer(self, obs: dict) -> dict:
        return {"actions": np.zeros((15, 8), np.float32)}

    def reset(self) -> None:
        pass

    def close(self) -> None:
        pass


class StubProgress:
    """Success from the start for odd episodes (each then ends after STEPS_AFTER_SUCCESS)."""

    def __init__(self, success: bool) -> None:
        self.success = success
        self.reached = {"reached": success}
        self.first_step = {}

    def update(self, env: object) -> None:
        pass


@pytest.fixture
def stub_progress(monkeypatch: pytest.MonkeyPatch) -> None:
    real_reset = run.reset_episode

    def reset(env, task, seed: int, episode: int):  # type: ignore[no-untyped-def]
        obs, _ = real_reset(env, task, seed, episode)
        return obs, StubProgress(success=episode % 2 == 1)

    monkeypatch.setattr(run, "reset_episode", reset)


def test_run_records_every_episode_and_promotes_the_successes(
    stub_progress: None, client: TestClient, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    client.put(f"/v1/tasks/{TASK.name}", json={"prompt": TASK.prompt})
    monkeypatch.setattr(run, "connect", lambda *args, **kwargs: StillPolicy())
    monkeypatch.setattr(
        run,
        "RestClient",
        lambda url, api_key=None: RestClient(url, api_key, transport=served_by(client)),
    )
    argv = ["--server", "ws://127.0.0.1:9/", "--task", TASK.name, "--episodes", "3"]
    argv += ["--out", str(tmp_path / "out"), "--video", "none", "--max-steps", str(MAX_STEPS)]
    assert run.main([*argv, "--record", str(tmp_path / "rec"), "--promote-successes"]) == 0

    paths = sorted((tmp_path / "rec" / TASK.name).glob("demo_*.npz"))
    assert [read_outcome(p)["success"] for p in paths] == [False, True, False]  # type: ignore[index]
    steps = [len(load_demo(p)[schema.ACTIONS]) for p in paths]
    assert steps == [MAX_STEPS, run.STEPS_AFTER_SUCCESS, MAX_STEPS]
    assert load_demo(paths[0])[schema.TOP_IMAGE].shape[1:] == (224, 224, 3)

    demos = client.get(f"/v1/tasks/{TASK.name}/demos").json()["demos"]
    assert [d["steps"] for d in demos] == [run.STEPS_AFTER_SUCCESS]
    record = json.loads((tmp_path / "out" / "episode_0001.json").read_text())
    assert record["promoted_demo_id"] == demos[0]["demo_id"]
    assert record["recorded"] == str(paths[1])
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["promoted"] == 1


def test_rest_url_from_the_websocket_address() -> None:
    assert run.rest_url("ws://10.0.0.2:8000/infer?task=x") == "http://10.0.0.2:8000"
    assert run.rest_url("wss://robots.example") == "https://robots.example"
    assert run.rest_url("http://127.0.0.1:8000") == "http://127.0.0.1:8000"
    assert run.rest_url("127.0.0.1:8000") == "http://127.0.0.1:8000"
