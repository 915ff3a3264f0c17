"""experiments.drift: the neighbours a closed loop retrieved, scored against the demos' aux."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_demo

from client.chunking import first_close
from client.demos import aux_labels_path
from experiments import drift

AUX_WIDTH = 45  # sim_client.tasks.aux_labels: goal (5), 12 slots x 3, TCP (3), yaw


def aux_for(tcp_xy: np.ndarray, object_xy: tuple[float, float]) -> np.ndarray:
    aux = np.full((len(tcp_xy), AUX_WIDTH), np.nan, dtype=np.float32)
    aux[:, 0:2] = object_xy
    aux[:, 41:43] = tcp_xy
    return aux


def write_demo(folder: Path, index: int, aux: np.ndarray, close_at: int, seed: int) -> None:
    demo = make_demo(steps=len(aux), size=32, seed=seed)
    demo["actions"][:, 7] = (np.arange(len(aux)) >= close_at).astype(np.float32)
    path = folder / f"demo_{index:04d}.npz"
    np.savez(path, **demo)
    np.save(aux_labels_path(path), aux)


def write_episode(folder: Path, tcp: list, target: list, gripper: list, queries: list) -> None:
    actions = [[0.0] * 7 + [g] for g in gripper]
    trace = {"tcp": tcp, "target": target, "action": actions}
    record = {"episode": 0, "trace": trace, "queries": queries}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "episode_0000.json").write_text(json.dumps(record))


@pytest.fixture
def taught(tmp_path: Path) -> tuple[Path, Path]:
    """Two demos of task t: the hand walks (0, 0) -> (0.4, 0) onto an object at (0.4, 0)
    and (0.4, 0.1); and one episode whose hand stays 0.1 m short of its object."""
    demos = tmp_path / "demos" / "t"
    demos.mkdir(parents=True)
    (demos / "task.json").write_text(json.dumps({"task_id": "t", "prompt": "reach"}))
    walk = np.stack([np.linspace(0, 0.4, 5), np.zeros(5)], 1)
    write_demo(demos, 0, aux_for(walk, (0.4, 0.0)), close_at=4, seed=0)
    write_demo(demos, 1, aux_for(walk + np.array([0.0, 0.1]), (0.4, 0.1)), close_at=4, seed=1)
    episodes = tmp_path / "eval" / "episodes" / "replay" / "t"
    near = [  # demo-000001 is the first uploaded file, demo_0000
        {"step": 0, "nearest": {"demo_id": "demo-000001", "step": 0, "distance": 1.0}},
        {"step": 1, "nearest": {"demo_id": "demo-000002", "step": 4, "distance": 1.0}},
        {"step": 2, "nearest": {"demo_id": "demo-000001", "step": 3, "distance": 1.0}},
    ]
    tcp = [[0.0, 0.0, 0.1], [0.1, 0.0, 0.1], [0.2, 0.0, 0.1]]
    target = [[0.3, 0.0, 0.0, 0.0, 0.0]] * 3
    write_episode(episodes, tcp, target, gripper=[0.0, 0.0, 1.0], queries=near)
    return tmp_path / "eval", tmp_path / "demos"


def test_closed_loop_scores_the_retrieved_steps_before_the_first_close(
    taught: tuple[Path, Path],
) -> None:
    eval_dir, demos = taught
    figures = drift.score(eval_dir, demos, None, Path("unused"))["replay"]["t"]
    # step 0: own offset 0.3, demo_0000 step 0's 0.4 -> 10 cm; step 1: own 0.2 against
    # demo_0001's 0 at its grasp -> 20 cm; step 2 is the first close, so not counted
    assert figures["queries"] == 2
    assert figures["mismatch_cm_p50"] == pytest.approx(15.0, abs=1e-3)
    assert figures["closed"] == 1
    assert figures["at_first_close_cm_p50"] == pytest.approx(10.0, abs=1e-3)
    assert "| replay | t | 1 | 15.0 | - | 10.0 (1) |" in drift.table({"replay": {"t": figures}})


def test_teacher_forced_mismatch_leaves_each_demo_out(
    taught: tuple[Path, Path], tmp_path: Path
) -> None:
    eval_dir, demos = taught
    results = drift.score(eval_dir, demos, "thumbnail@32/pool2x2", tmp_path / "cache")
    # both demos walk the same offsets (the second shifted with its object) and their frames
    # brighten step by step, so each step's nearest is the other demo's same step: 0 cm
    assert results["teacher-forced"]["t"] == pytest.approx(0.0, abs=1e-6)
    assert "teacher-forced" not in drift.table(results).split("\n", 2)[2]


def test_an_episode_without_a_trace_or_a_demo_without_aux_is_refused(
    taught: tuple[Path, Path],
) -> None:
    eval_dir, demos = taught
    episode = eval_dir / "episodes" / "replay" / "t" / "episode_0000.json"
    record = json.loads(episode.read_text())
    episode.write_text(json.dumps({**record, "trace": None}))
    with pytest.raises(SystemExit, match="--trace"):
        drift.score(eval_dir, demos, None, Path("unused"))
    episode.write_text(json.dumps(record))
    aux_labels_path(demos / "t" / "demo_0001.npz").unlink()
    with pytest.raises(SystemExit, match="aux labels"):
        drift.score(eval_dir, demos, None, Path("unused"))


def test_a_task_done_with_a_closed_gripper_has_no_window_before_its_close() -> None:
    assert first_close(np.array([1.0, 1.0])) == 0
    assert first_close(np.array([0.0, 0.2])) == 2
    assert first_close(np.array([0.0, 0.5, 0.51])) == 2  # above 0.5 closes, as executed
