"""Every scripted expert succeeds on every task (physics only, no rendering: fast)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import tasks as task_lib
from sim_client.env import FrankaEnv
from sim_client.episode import (
    NOISE_CORRELATION,
    JointNoise,
    make_env,
    reset_episode,
    run_expert_episode,
)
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


def test_joint_noise_is_correlated_with_the_asked_spread() -> None:
    noise = JointNoise(0.08, np.random.default_rng(0))
    draws = np.stack([noise.perturb(np.zeros(8))[:7] for _ in range(4000)])
    assert np.std(draws[500:]) == pytest.approx(0.08, rel=0.15)
    lag1 = np.corrcoef(draws[500:-1].ravel(), draws[501:].ravel())[0, 1]
    assert lag1 == pytest.approx(NOISE_CORRELATION, abs=0.05)
    action = np.arange(8, dtype=np.float32)
    np.testing.assert_array_equal(JointNoise(0.0, np.random.default_rng(0)).perturb(action), action)
    assert noise.perturb(action)[7] == action[7]  # the gripper is never perturbed


def test_noisy_expert_episodes_record_the_experts_own_actions() -> None:
    """Under DART-style noise the arm visits other states (so other expert actions are
    recorded) and the expert still succeeds; the recorded actions stay the expert's."""
    task = task_lib.get_task("put-red-block-in-bowl")
    env = physics_env(task)
    clean = run_expert_episode(env, task, seed=2, episode=0)
    noisy = run_expert_episode(env, task, seed=2, episode=0, action_noise=0.08)
    assert clean.success and noisy.success
    a, b = np.stack(clean.actions), np.stack(noisy.actions)
    assert not np.array_equal(a[: min(len(a), len(b))], b[: min(len(a), len(b))])
    assert np.abs(b[:, :7]).max() <= EXPERT_MAX_JOINT_VEL + 1e-6  # the expert's, not noisy
    assert set(np.unique(b[:, 7])) <= {0.0, 1.0}
