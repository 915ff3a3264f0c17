"""The sim environment: shapes and dtypes, seeded resets, action checks, the task list."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from client import schema
from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE, IMAGE_SIZE, ActionError, check_action
from sim_client.episode import make_env, reset_episode
from sim_client.scene import HOME_QPOS

TASK = task_lib.get_task("put-red-block-in-bowl")


@pytest.fixture(scope="module")
def env():
    env = make_env(TASK, render=True)
    yield env
    env.close()


def test_reset_and_step_give_droid_observations(env) -> None:
    obs, _ = reset_episode(env, TASK, seed=0, episode=0)
    for o in (obs, env.step(np.zeros(schema.ACTION_DIM))):
        for key in schema.IMAGE_KEYS:
            assert o[key].shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
            assert o[key].dtype == np.uint8
            assert o[key].std() > 5, f"{key} looks blank"
        assert o[schema.STATE].shape == (schema.STATE_DIM,)
        assert o[schema.STATE].dtype == np.float32
        assert 0.0 <= o[schema.STATE][schema.GRIPPER_INDEX] <= 1.0
        assert o[schema.PROMPT] == TASK.prompt
    assert env.steps == 1


def test_seeded_resets_repeat_and_differ(env) -> None:
    def start(seed: int, episode: int) -> np.ndarray:
        reset_episode(env, TASK, seed, episode)
        return np.concatenate([env.body_pos(o.body) for o in TASK.objects] + [env.arm_qpos])

    np.testing.assert_array_equal(start(0, 3), start(0, 3))
    assert np.abs(start(0, 3) - start(0, 4)).max() > 0.01
    assert np.abs(start(0, 3) - start(1, 3)).max() > 0.01


def test_initial_positions_spread_across_the_table() -> None:
    xs, ys, yaws = [], [], []
    for i in range(40):
        layout = TASK.sample_layout(np.random.default_rng(i))
        x, y, yaw = layout.objects["red_block"]
        xs.append(x), ys.append(y), yaws.append(yaw)
    assert np.ptp(xs) > 0.2 and np.ptp(ys) > 0.35 and np.ptp(yaws) > 1.0


def test_joint_velocity_action_moves_the_joint(env) -> None:
    reset_episode(env, TASK, seed=0, episode=0)
    q0 = env.arm_qpos
    action = np.zeros(8)
    action[0] = 0.5  # rad/s for 1/15 s
    for _ in range(3):
        env.step(action)
    moved = env.arm_qpos - q0
    assert moved[0] == pytest.approx(0.5 * 3 / schema.CONTROL_HZ, rel=0.15)
    assert np.abs(moved[1:]).max() < 0.01


def test_gripper_action_one_closes(env) -> None:
    reset_episode(env, TASK, seed=0, episode=0)
    assert env.state()[7] < 0.05  # open at reset
    for _ in range(8):
        obs = env.step(np.r_[np.zeros(7), 1.0])
    assert obs[schema.STATE][7] > 0.9
    for _ in range(8):
        obs = env.step(np.zeros(8))
    assert obs[schema.STATE][7] < 0.1


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(7), "shape"),
        (np.zeros((2, 8)), "shape"),
        (np.r_[np.zeros(7), np.nan], "non-finite"),
        (np.r_[np.inf, np.zeros(7)], "non-finite"),
        ("fast", "numeric"),
    ],
)
def test_bad_actions_are_rejected(env, action, message: str) -> None:
    reset_episode(env, TASK, seed=0, episode=0)
    with pytest.raises(ActionError, match=message):
        env.step(action)
    assert env.steps == 0  # nothing was executed


def test_out_of_range_actions_are_clipped(env) -> None:
    clipped = check_action(np.array([3.0, -2.0, 0.5, 0, 0, 0, 0, 1.7]))
    np.testing.assert_allclose(clipped, [1.0, -1.0, 0.5, 0, 0, 0, 0, 1.0])
    assert check_action(np.r_[np.zeros(7), -0.5])[7] == 0.0  # gripper lives in [0, 1]
    reset_episode(env, TASK, seed=0, episode=0)
    env.step(np.full(8, 5.0))
    assert env.clipped_actions == 1
    assert np.abs(env.data.ctrl[:7]).max() <= 1.0


def test_suite_shape() -> None:
    priming = task_lib.tasks_in_split(task_lib.PRIMING)
    held_out = task_lib.tasks_in_split(task_lib.HELD_OUT)
    assert len(priming) >= 12 and len(held_out) >= 6
    for task in task_lib.SUITE:
        assert re.match(schema.TASK_ID_PATTERN, task.name)
        assert len(task.waypoints) >= 3
    families = {t.family for t in held_out}
    assert {"unseen-object", "unseen-grasp", "changed-scene", "two-stage"} <= families
    assert any(f.startswith("novel-motion") for f in families)


def test_unseen_objects_are_not_in_priming() -> None:
    priming_objects = {o for t in task_lib.tasks_in_split(task_lib.PRIMING) for o in t.objects}
    shapes = {o.shape for o in priming_objects}
    colours = {o.rgba for o in priming_objects}
    unseen = task_lib.get_task("put-pink-egg-in-bowl").objects[0]
    assert unseen.shape not in shapes and unseen.rgba not in colours
    assert len(task_lib.get_task("put-pink-egg-in-bowl").objects) > 1  # with a distractor
    dish = task_lib.get_task("move-purple-dish-left").objects[0]
    assert dish not in priming_objects and dish.shape not in shapes


def test_tasks_json_cli() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sim_client.tasks", "--json"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    listed = json.loads(out)
    assert [t["name"] for t in listed] == [t.name for t in task_lib.SUITE]
    assert set(listed[0]) == {"name", "split", "prompt", "family"}
    assert {t["split"] for t in listed} == {"priming", "held-out"}


def test_home_noise_sets_the_spread_of_start_poses() -> None:
    """A wide spread (for demos whose start joints must not say where the reach goes)
    moves the arm's start pose by up to that much per joint; the default stays narrow."""

    def start_offsets(home_noise: float) -> np.ndarray:
        env = make_env(TASK, render=False, home_noise=home_noise)
        try:
            starts = []
            for i in range(6):
                reset_episode(env, TASK, seed=0, episode=i)
                starts.append(env.arm_qpos - HOME_QPOS)
            return np.abs(np.stack(starts))
        finally:
            env.close()

    narrow, wide = start_offsets(HOME_NOISE), start_offsets(0.3)
    assert narrow.max() <= HOME_NOISE + 0.01
    assert 0.2 < wide.max() <= 0.31
    with pytest.raises(ValueError, match="home_noise"):
        make_env(TASK, render=False, home_noise=-0.1)
