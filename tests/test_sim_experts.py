"""Every scripted expert succeeds on every task (physics only, no rendering: fast)."""

from __future__ import annotations

import numpy as np
import pytest

from client import schema
from client.schema import GRIPPER_INDEX
from sim_client import tasks as task_lib
from sim_client.env import FrankaEnv
from sim_client.episode import (
    NOISE_CORRELATION,
    JointNoise,
    make_env,
    reset_episode,
    run_expert_episode,
    staged_miss,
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


def _closed_on_open_labels(result) -> int:
    """Steps before the first grasp where the gripper is closed but the demo says open."""
    grasps = [step for name, step in result.info["first_step"].items() if "grasped" in name]
    grasp = min(grasps, default=result.steps)
    state = np.stack([o[schema.STATE] for o in result.observations])[:grasp]
    labels = np.stack(result.actions)[:grasp]
    return int(((state[:, GRIPPER_INDEX] > 0.5) & (labels[:, GRIPPER_INDEX] < 0.5)).sum())


GRASPING = [t for t in task_lib.SUITE if t.goal.miss_target() is not None]


@pytest.mark.parametrize("task", GRASPING, ids=lambda t: t.name)
def test_a_staged_miss_closes_on_nothing_and_the_demo_shows_the_recovery(
    task: task_lib.Task,
) -> None:
    """The arm closes beside the object first; the demo's labels say open and go back, and
    the expert still finishes the task. The same episode without the miss never closes
    before its grasp while the labels say open."""
    env = physics_env(task)
    staged = run_expert_episode(env, task, 3, 0, action_noise=0.08, miss_rate=1.0)
    assert staged.success, staged.info
    assert _closed_on_open_labels(staged) >= 3
    plain = run_expert_episode(env, task, 3, 0, action_noise=0.08)
    assert _closed_on_open_labels(plain) == 0


def test_no_staged_miss_where_the_plan_grasps_nothing_at_its_centre() -> None:
    """A push grasps nothing; a dish is held at its rim."""
    for name in ("push-brown-box-right", "move-purple-dish-left"):
        task = task_lib.get_task(name)
        assert task.goal.miss_target() is None
        assert staged_miss(physics_env(task), task, 0, 0, rate=1.0) is None
