"""Runs become demos: record every control step a robot executes, with the episode's outcome.

    recorder = EpisodeRecorder()
    executor = RecordingExecutor(ChunkExecutor(policy), recorder)
    executor.reset()
    while not done:
        robot.apply(executor.act(robot.observation()))   # obs + the action executed
    episode = recorder.finish(success=task_done)         # a demo of our format, or None
    save_recorded(episode, "runs/pick-cube", task_id="pick-cube", prompt="pick up the cube")

What is recorded is what the robot did: the observation it sent and the action it then
executed (after the executor's clipping and gripper binarisation), one pair per control
step. ``RecordingPolicy`` does the same for an openpi-style policy whose ``infer`` returns
the one action of this step (openpi's ``ActionChunkBroker``); ``EpisodeRecorder.record``
serves any other loop. Observations may use any key set the server takes (ours, openpi's
DROID keys, RICL's); they are stored on our names.

On disk an episode is a demo of our layout (``demo_0003.npz``, client/demos.py) plus
``demo_0003.outcome.json`` ({"success": ..., "steps": ..., ...}); ``ricl upload`` takes
such a directory like any other and skips the unsuccessful episodes unless told otherwise.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from client.contract import check_observation
from client.demos import Demo, DemoFormatError, demo_paths, save_demo, write_task_file
from client.schema import ACTION_DIM, ACTIONS, PROMPT, SIDE_IMAGE, STATE, TOP_IMAGE, WRIST_IMAGE

OUTCOME_SUFFIX = ".outcome.json"


@dataclass
class RecordedEpisode:
    """One recorded run: the demo (our keys + prompt) and how it ended."""

    demo: Demo
    success: bool
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.demo[ACTIONS])

    def outcome(self) -> dict[str, Any]:
        return {"success": self.success, "steps": self.steps, **self.info}


class EpisodeRecorder:
    """Collects (observation, executed action) pairs of one episode at a time."""

    def __init__(self) -> None:
        self._steps: list[tuple[dict[str, Any], np.ndarray]] = []
        self._prompt: str | None = None

    def __len__(self) -> int:
        return len(self._steps)

    def reset(self) -> None:
        """Forget the episode in progress (a new episode starts)."""
        self._steps = []
        self._prompt = None

    def record(self, obs: Mapping[str, Any], action: Any) -> None:
        """One control step: the observation and the (8,) action executed after it."""
        parts = check_observation(dict(obs))
        executed = np.asarray(action, dtype=np.float32)
        if executed.shape != (ACTION_DIM,):
            raise ValueError(
                f"record the one action executed at this step, shape ({ACTION_DIM},); got "
                f"{executed.shape}: slice the chunk (ChunkExecutor or ActionChunkBroker do)"
            )
        step = {
            TOP_IMAGE: np.array(parts["top_image"], dtype=np.uint8),
            SIDE_IMAGE: np.array(parts["side_image"], dtype=np.uint8),
            WRIST_IMAGE: np.array(parts["wrist_image"], dtype=np.uint8),
            STATE: np.array(parts["state"], dtype=np.float32),
        }
        self._prompt = self._prompt or parts["prompt"]
        self._steps.append((step, executed.copy()))

    def finish(self, success: bool, **info: Any) -> RecordedEpisode | None:
        """The episode so far as a demo with its outcome (None when no step was recorded);
        the recorder starts afresh."""
        if not self._steps:
            self.reset()
            return None
        observations = [obs for obs, _ in self._steps]
        demo: Demo = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
        demo[ACTIONS] = np.stack([action for _, action in self._steps])
        if self._prompt:
            demo[PROMPT] = self._prompt
        self.reset()
        return RecordedEpisode(demo=demo, success=bool(success), info=dict(info))


class Executor(Protocol):
    def act(self, obs: dict) -> np.ndarray: ...

    def reset(self) -> None: ...


class RecordingExecutor:
    """Wraps a ChunkExecutor (anything with ``act``/``reset``): every executed action recorded.

    Other attributes (``queries``, ``num_queries``, ...) are the wrapped executor's.
    """

    def __init__(self, executor: Executor, recorder: EpisodeRecorder) -> None:
        self.executor = executor
        self.recorder = recorder

    def act(self, obs: dict) -> np.ndarray:
        action = self.executor.act(obs)
        self.recorder.record(obs, action)
        return action

    def reset(self) -> None:
        self.executor.reset()
        self.recorder.reset()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.executor, name)


class StepPolicy(Protocol):
    def infer(self, obs: dict) -> dict: ...

    def reset(self) -> None: ...


class RecordingPolicy:
    """Wraps an openpi-style policy that returns this step's action: ``infer(obs)["actions"]``
    of shape (8,), as openpi's ActionChunkBroker does. A chunk-returning policy is refused
    (which of its actions ran is not known here): wrap it in a ChunkExecutor instead."""

    def __init__(self, policy: StepPolicy, recorder: EpisodeRecorder) -> None:
        self.policy = policy
        self.recorder = recorder

    def infer(self, obs: dict) -> dict:
        result = self.policy.infer(obs)
        self.recorder.record(obs, result["actions"])
        return result

    def reset(self) -> None:
        self.policy.reset()
        self.recorder.reset()


# -- on disk ------------------------------------------------------------------------------


def outcome_path(demo_path: str | os.PathLike) -> Path:
    """``demo_0003.npz`` -> ``demo_0003.outcome.json``."""
    path = Path(demo_path)
    return path.with_name(f"{path.stem}{OUTCOME_SUFFIX}")


def read_outcome(demo_path: str | os.PathLike) -> dict[str, Any] | None:
    """A recorded demo's outcome, or None for a demo that is not a recorded run."""
    path = outcome_path(demo_path)
    if not path.exists():
        return None
    try:
        outcome = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DemoFormatError(f"{path}: not valid JSON ({exc}); delete or fix it") from exc
    if not isinstance(outcome, dict) or not isinstance(outcome.get("success"), bool):
        raise DemoFormatError(f"{path}: must be a JSON object with a boolean 'success'")
    return outcome


def save_recorded(
    episode: RecordedEpisode,
    task_dir: str | os.PathLike,
    task_id: str,
    prompt: str,
    description: str | None = None,
) -> Path:
    """Write the episode as the next ``demo_NNNN.npz`` of ``task_dir`` (task.json made if
    missing) and its outcome beside it; returns the demo's path."""
    task_dir = Path(task_dir)
    if not (task_dir / "task.json").exists():
        write_task_file(task_dir, task_id, prompt, description)
    numbers = [int(p.stem[5:]) for p in demo_paths(task_dir) if p.stem[5:].isdigit()]
    path = task_dir / f"demo_{max(numbers, default=-1) + 1:04d}.npz"
    # The outcome first: a demo file never exists without it (save_demo renames atomically).
    outcome_path(path).write_text(json.dumps(episode.outcome(), indent=2) + "\n")
    return save_demo(path, episode.demo)
