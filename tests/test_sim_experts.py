"""Every scripted expert succeeds on every task (physics only, no rendering: fast)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import tasks as task_lib
from sim_client.env import FrankaEnv
from sim_client.episode import make_env, reset_episode, run_expert_episode
from sim_client.expert import EXPERT_MAX_JOINT_VEL

SEEDS = (0, 7)
_ENVS: dict[str, FrankaEnv] = {}


def physics_env(task: task_lib.Task) -> FrankaEnv:
    """One compiled model per task for the whole module (no rendering)."""
    if task.name not in _ENVS:
        _ENVS[task.name] = make_env(task, render=False)
    return _ENVS[task.name]


@pytest.mark.parametrize("task", task_lib.SUITE, ids=lambda t: t.name)
def test_expert_succeeds(task: task_lib.Task) -> None:
    env = physics_env(task)
    for seed in SEEDS:
        result = run_expert_episode(env, task, seed=seed, episode=0, record=True)
        assert result.success, f"{task.name} seed {seed}: {result.waypoints} {result.info}"
        assert all(result.waypoints.values()), result.waypoints
        actions = np.stack(result.actions)
        assert np.abs(actions[:, :7]).max() <= EXPERT_MAX_JOINT_VEL + 1e-6
        assert set(np.unique(actions[:, 7])) <= {0.0, 1.0}
        assert len(result.observations) == len(result.actions) == result.steps


@pytest.mark.slow
@pytest.mark.parametrize("task", task_lib.SUITE, ids=lambda t: t.name)
def test_expert_success_rate_over_20_episodes(task: task_lib.Task) -> None:
    env = physics_env(task)
    wins = sum(run_expert_episode(env, task, 0, i, record=False).success for i in range(20))
    assert wins >= 19, f"{task.name}: {wins}/20"


def test_no_waypoint_before_the_robot_moves() -> None:
    """Checks are not trivially true: a robot that holds still reaches nothing."""
    for task in task_lib.SUITE:
        env = physics_env(task)
        _, progress = reset_episode(env, task, 0, 0)
        for _ in range(20):
            env.step(np.zeros(8))
            progress.update(env)
        assert not any(progress.reached.values()), f"{task.name}: {progress.reached}"
