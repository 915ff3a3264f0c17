"""Runs become demos: the recorder over ChunkExecutor and step policies, `ricl upload`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_demo, observation_from
from test_client_cli import run as run_cli
from test_client_rest import FakeApi

from client import cli, schema
from client.chunking import ChunkExecutor
from client.demos import load_demo, load_task_dir
from client.recorder import (
    EpisodeRecorder,
    RecordingExecutor,
    RecordingPolicy,
    outcome_path,
    read_outcome,
    save_recorded,
)
from client.rest import RestClient

STEPS = 7


class ChunkPolicy:
    """Chunks whose actions run past [-1, 1] and whose gripper is 0.7 (binarised to 1)."""

    def __init__(self) -> None:
        self.calls = 0

    def infer(self, obs: dict) -> dict:
        self.calls += 1
        chunk = np.full((15, 8), 1.5 * self.calls, np.float32) * np.arange(1, 16)[:, None]
        chunk[:, 7] = 0.7
        return {"actions": chunk}

    def reset(self) -> None:
        self.calls = 0


def record_episode(success: bool) -> tuple[list[np.ndarray], dict, object]:
    source = make_demo(steps=STEPS, size=32)
    recorder = EpisodeRecorder()
    executor = RecordingExecutor(ChunkExecutor(ChunkPolicy()), recorder)
    executor.reset()
    executed = [executor.act(observation_from(source, t, "pick it")) for t in range(STEPS)]
    assert executor.num_queries == 3  # the wrapped executor's attributes pass through
    return executed, source, recorder.finish(success=success, seed=3)


def test_executor_records_each_observation_and_the_action_executed() -> None:
    executed, source, episode = record_episode(success=True)
    demo = episode.demo  # type: ignore[attr-defined]
    np.testing.assert_array_equal(demo[schema.ACTIONS], np.stack(executed))
    assert demo[schema.ACTIONS].max() == 1.0 and set(demo[schema.ACTIONS][:, 7]) == {1.0}
    for key in (*schema.IMAGE_KEYS, schema.STATE):
        np.testing.assert_array_equal(demo[key], source[key])
    assert demo[schema.PROMPT] == "pick it"
    assert episode.outcome() == {"success": True, "steps": STEPS, "seed": 3}  # type: ignore[attr-defined]


def test_a_new_episode_starts_empty() -> None:
    recorder = EpisodeRecorder()
    executor = RecordingExecutor(ChunkExecutor(ChunkPolicy()), recorder)
    executor.act(observation_from(make_demo(steps=2), 0))
    executor.reset()
    assert len(recorder) == 0 and recorder.finish(success=True) is None


def test_step_policy_recorded_and_chunks_refused() -> None:
    class StepPolicy:
        def __init__(self, actions: np.ndarray) -> None:
            self.actions = actions

        def infer(self, obs: dict) -> dict:
            return {"actions": self.actions}

        def reset(self) -> None:
            pass

    demo = make_demo(steps=2)
    recorder = EpisodeRecorder()
    RecordingPolicy(StepPolicy(np.arange(8.0)), recorder).infer(observation_from(demo, 0))
    assert len(recorder) == 1
    with pytest.raises(ValueError, match="ChunkExecutor or ActionChunkBroker"):
        RecordingPolicy(StepPolicy(np.zeros((15, 8))), recorder).infer(observation_from(demo, 1))


def test_droid_observations_are_stored_on_our_names() -> None:
    demo = make_demo(steps=1)
    obs = {
        "observation/exterior_image_1_left": demo[schema.TOP_IMAGE][0],
        "observation/exterior_image_2_left": demo[schema.SIDE_IMAGE][0],
        "observation/wrist_image_left": demo[schema.WRIST_IMAGE][0],
        "observation/joint_position": demo[schema.STATE][0][:7],
        "observation/gripper_position": demo[schema.STATE][0][7:],
        "prompt": "pick",
    }
    recorder = EpisodeRecorder()
    recorder.record(obs, np.zeros(8))
    episode = recorder.finish(success=False)
    assert episode is not None
    np.testing.assert_allclose(episode.demo[schema.STATE], demo[schema.STATE])
    np.testing.assert_array_equal(episode.demo[schema.SIDE_IMAGE], demo[schema.SIDE_IMAGE])


def recorded_dir(tmp_path: Path) -> Path:
    task_dir = tmp_path / "runs" / "pick-cube"
    for success in (True, False, True):
        episode = record_episode(success)[2]
        save_recorded(episode, task_dir, "pick-cube", "pick up the cube")  # type: ignore[arg-type]
    return task_dir


def test_saved_runs_are_demos_of_our_layout_with_their_outcome(tmp_path: Path) -> None:
    task_dir = load_task_dir(recorded_dir(tmp_path))
    assert task_dir.prompt == "pick up the cube"
    assert [p.name for p in task_dir.demo_paths] == [f"demo_000{i}.npz" for i in range(3)]
    assert [read_outcome(p)["success"] for p in task_dir.demo_paths] == [True, False, True]  # type: ignore[index]
    assert len(load_demo(task_dir.demo_paths[1])[schema.ACTIONS]) == STEPS
    assert json.loads(outcome_path(task_dir.demo_paths[0]).read_text())["steps"] == STEPS


@pytest.fixture
def api(monkeypatch: pytest.MonkeyPatch) -> FakeApi:
    fake = FakeApi()

    def make_client(base_url: str, api_key: str | None = None, timeout_s: float = 60):  # type: ignore[no-untyped-def]
        import httpx

        return RestClient(base_url, api_key, timeout_s, transport=httpx.MockTransport(fake))

    monkeypatch.setattr(cli, "RestClient", make_client)
    return fake


def test_upload_takes_the_successful_runs(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    root = recorded_dir(tmp_path).parent
    assert run_cli("upload", "--task", "pick-cube", str(root), "--no-progress") == 0
    assert len(api.demos["pick-cube"]) == 2
    assert "skipping 1 recorded run(s) that failed" in capsys.readouterr().out
    assert run_cli("upload", "--task", "pick-cube", str(root), "--include-failures") == 0
    assert len(api.demos["pick-cube"]) == 5


def test_upload_of_only_failed_runs_is_refused(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    task_dir = tmp_path / "pick-cube"
    save_recorded(record_episode(False)[2], task_dir, "pick-cube", "pick")  # type: ignore[arg-type]
    assert run_cli("upload", "--task", "pick-cube", str(task_dir)) == 1
    assert "--include-failures" in capsys.readouterr().err and "pick-cube" not in api.tasks
