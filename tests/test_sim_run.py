"""Demo collection and the closed-loop robot client against a real in-process server.

The server (uvicorn on 127.0.0.1, a free port) serves the retrieve-and-play policy
with the small test encoder; demos come from `sim_client.collect`, go up through
`client.rest`, and `sim_client.run` / `sim_client.evaluate` drive the robot over the
openpi websocket.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_ENCODER
from live_server import running_server

from client import schema
from client.demos import aux_labels_path, load_demo, load_task_dir
from client.rest import RestClient
from server.settings import Settings
from sim_client import collect, evaluate, labels, run, trace
from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE
from sim_client.episode import Perturbation
from sim_client.scene import HOME_QPOS

TASK = task_lib.get_task("put-red-block-in-bowl")
MAX_STEPS = 45  # 3 s of control: enough to exercise the loop, short enough for CI


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    data = tmp_path_factory.mktemp("server-data")
    settings = Settings(data_dir=data, policy="retrieve-and-play", encoder=TEST_ENCODER)
    with running_server(settings) as url:
        yield url


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory, server_url: str) -> Path:
    """Two expert demos collected and uploaded by the collect CLI."""
    out = tmp_path_factory.mktemp("demos")
    collect.main(
        ["--task", TASK.name, "--demos", "2", "--out", str(out), "--workers", "1",
         "--upload", server_url]
    )  # fmt: skip
    return out


def test_collect_uploads_the_task_and_its_demos(server_url: str, demo_root: Path) -> None:
    with RestClient(server_url) as rest:
        task = rest.get_task(TASK.name)
        assert task["prompt"] == TASK.prompt
        assert len(rest.list_demos(TASK.name)) == 2


def test_collect_writes_the_upload_format(demo_root: Path) -> None:
    task_dir = load_task_dir(demo_root / TASK.name)
    assert task_dir.task_id == TASK.name and task_dir.prompt == TASK.prompt
    assert [p.name for p in task_dir.demo_paths] == ["demo_0000.npz", "demo_0001.npz"]
    with np.load(task_dir.demo_paths[0], allow_pickle=False) as raw:
        assert set(raw.files) == {*schema.DEMO_KEYS, schema.PROMPT}
        steps = raw[schema.ACTIONS].shape[0]
        for key in schema.IMAGE_KEYS:
            assert raw[key].shape == (steps, 224, 224, 3) and raw[key].dtype == np.uint8
        assert raw[schema.STATE].shape == (steps, 8) and raw[schema.STATE].dtype == np.float32
        assert raw[schema.ACTIONS].dtype == np.float32
        assert str(raw[schema.PROMPT]) == TASK.prompt
        actions, states = raw[schema.ACTIONS], raw[schema.STATE]
    assert np.abs(actions).max() <= 1.0
    # The action at step t is executed after observing step t: state[t+1] follows it.
    dq = (states[1:, :7] - states[:-1, :7]) * schema.CONTROL_HZ
    assert np.median(np.abs(dq - actions[:-1, :7])) < 0.02
    load_demo(task_dir.demo_paths[1])  # the client's own validation accepts it
    manifest = json.loads((demo_root / TASK.name / "collect.json").read_text())
    assert [d["episode"] for d in manifest["demos"]] == [0, 1]


def test_wide_start_demos_record_their_spread_and_replay(tmp_path: Path) -> None:
    """collect.json keeps --home-noise and --miss-rate, so `sim_client.labels` replays the
    same states (it reports a demo whose replay differs)."""
    out = tmp_path / "wide"
    collect.main(["--task", TASK.name, "--demos", "1", "--out", str(out), "--workers", "1",
                  "--home-noise", "0.3", "--miss-rate", "1"])  # fmt: skip
    task_dir = out / TASK.name
    manifest = json.loads((task_dir / "collect.json").read_text())
    assert manifest["home_noise"] == 0.3 and manifest["miss_rate"] == 1.0
    demo = task_dir / "demo_0000.npz"
    with np.load(demo, allow_pickle=False) as raw:
        assert np.abs(raw[schema.STATE][0, :7] - HOME_QPOS).max() > 0.05
    aux = np.load(aux_labels_path(demo), allow_pickle=False)
    aux_labels_path(demo).unlink()
    assert labels.main([str(out), "--workers", "1"]) == 0
    np.testing.assert_allclose(np.load(aux_labels_path(demo), allow_pickle=False), aux, atol=1e-6)


def test_a_manifest_gives_back_its_perturbation_and_older_ones_the_defaults() -> None:
    wide = Perturbation(action_noise=0.08, home_noise=0.3, miss_rate=1.0)
    assert Perturbation.from_json({"task": TASK.name, **wide.to_json()}) == wide
    older = Perturbation.from_json({"task": TASK.name, "action_noise": 0.08})  # before v3
    assert older == Perturbation(action_noise=0.08, home_noise=HOME_NOISE, miss_rate=0.0)


def test_collect_is_reproducible(demo_root: Path, tmp_path: Path) -> None:
    collect.main(["--task", TASK.name, "--demos", "1", "--out", str(tmp_path), "--workers", "1"])
    with (
        np.load(tmp_path / TASK.name / "demo_0000.npz", allow_pickle=False) as again,
        np.load(demo_root / TASK.name / "demo_0000.npz", allow_pickle=False) as first,
    ):
        np.testing.assert_array_equal(again[schema.ACTIONS], first[schema.ACTIONS])
        np.testing.assert_array_equal(again[schema.TOP_IMAGE], first[schema.TOP_IMAGE])


def test_collect_writes_aux_labels_that_a_replay_reproduces(demo_root: Path, tmp_path) -> None:
    """Per step, where the task's object is and where it goes; `sim_client.labels` makes the
    same file again from collect.json by replaying the episode."""
    demo = demo_root / TASK.name / "demo_0000.npz"
    aux = np.load(aux_labels_path(demo), allow_pickle=False)
    with np.load(demo, allow_pickle=False) as raw:
        steps = len(raw[schema.ACTIONS])
    assert aux.shape == (steps, 5 + 3 * len(task_lib.SCENE_ITEMS) + 4) and aux.dtype == np.float32
    assert np.abs(aux[0, :2] - aux[-1, :2]).max() > 0.05  # the object was moved
    items = len(task_lib.SCENE_ITEMS)
    slots = aux[:, 5 : 5 + 3 * items].reshape(steps, -1, 3)
    tcp, yaw = aux[:, -4:-1], aux[:, -1]
    assert np.isfinite(aux[:, -4:]).all() and (np.abs(yaw) <= np.pi + 1e-6).all()
    assert np.linalg.norm(tcp - aux[:, :3], axis=1).min() < 0.03  # the expert's grasp
    present = {o.key for o in (*TASK.objects, *TASK.receptacles)}
    for i, key in enumerate(task_lib.SCENE_ITEMS):  # every item of the scene, NaN otherwise
        assert np.isfinite(slots[:, i]).all() == (key in present)
    primary = task_lib.SCENE_ITEMS.index(TASK.objects[0].key)
    np.testing.assert_allclose(slots[:, primary], aux[:, :3])
    copy = tmp_path / TASK.name
    copy.mkdir()
    for name in ("demo_0000.npz", "collect.json", "task.json"):
        (copy / name).write_bytes((demo_root / TASK.name / name).read_bytes())
    manifest = json.loads((copy / "collect.json").read_text())
    manifest["demos"] = manifest["demos"][:1]
    (copy / "collect.json").write_text(json.dumps(manifest))
    assert labels.main([str(tmp_path), "--workers", "1"]) == 0
    np.testing.assert_allclose(np.load(aux_labels_path(copy / "demo_0000.npz")), aux, atol=1e-6)


def run_one_episode(server_url: str, out: Path, *options: str) -> dict:
    """sim_client.run for one episode of MAX_STEPS from seed 0; its episode record."""
    code = run.main(
        [
            "--server", server_url, "--task", TASK.name, "--episodes", "1", "--out", str(out),
            "--max-steps", str(MAX_STEPS), "--seed", "0", *options,
        ]
    )  # fmt: skip
    assert code == 0
    return json.loads((out / "episode_0000.json").read_text())


def test_run_loop_completes_and_records_an_episode(
    server_url: str, demo_root: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    record = run_one_episode(server_url, out, "--video", "gif")
    assert record["error"] is None
    assert record["steps"] == MAX_STEPS or record["success"]
    assert isinstance(record["success"], bool)
    assert set(record["waypoints"]) == set(TASK.waypoints)
    # Retrieve-and-play from the start of demo 0 (same initial conditions): it moves
    # toward the block, so at least the first waypoint is reached within 3 s.
    assert record["waypoints"]["reached"], record["waypoints"]
    assert record["num_queries"] == len(record["latency_ms"]) >= MAX_STEPS // 8
    assert all(ms > 0 for ms in record["latency_ms"])
    assert record["queries"][0]["executed"] == 3  # RICL's schedule before the grasp
    assert record["waits"] == record["num_queries"]  # synchronous: every query waits
    nearest = record["queries"][0]["nearest"]  # the retrieved step, for diagnostics
    assert nearest["demo_id"].startswith("demo-") and nearest["distance"] >= 0
    assert (out / record["video"]).stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1 and set(summary["waypoints"]) == set(TASK.waypoints)


def test_the_asynchronous_loop_waits_less_than_it_queries(
    server_url: str, demo_root: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    record = run_one_episode(server_url, out, "--video", "none", "--realtime", "--asynchronous")
    assert record["error"] is None and record["steps"] > 0
    # a loopback round trip is far below a chunk's second: only the first step waits
    # (a little slack for a loaded machine)
    assert 1 <= record["waits"] < record["num_queries"] // 2
    starts = [q["started"] for q in record["queries"] if q["executed"]]
    assert starts == sorted(starts) and starts[0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["asynchronous"] and summary["waits"] == record["waits"]


def test_a_traced_episode_is_compared_with_the_expert_from_the_same_start(
    server_url: str, demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    record = run_one_episode(server_url, out, "--video", "none", "--trace")
    steps = record["steps"]
    assert [len(record["trace"][k]) for k in ("tcp", "target", "action")] == [steps] * 3
    assert trace.main([str(out)]) == 0
    (row,) = json.loads((out / "trace.json").read_text())
    policy, expert = row["policy"], row["expert"]
    assert len(policy["distance_m"]) == steps
    # the same initial conditions: both start at the same distance from the block
    assert policy["start_distance_m"] == pytest.approx(expert["start_distance_m"], abs=1e-3)
    assert expert["first_step_within_reach"] is not None  # the expert gets there
    assert expert["reach_joint_speed"] > 0.05
    assert (out / "trace.png").stat().st_size > 5_000
    assert "| 0 |" in capsys.readouterr().out
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "episode_0000.json").write_text(json.dumps({"task": TASK.name}))
    with pytest.raises(SystemExit, match="no trace"):
        trace.main([str(tmp_path / "plain")])


def test_evaluate_writes_results_in_the_docs_shape(
    server_url: str, demo_root: Path, tmp_path: Path
) -> None:
    code = evaluate.main(
        [
            "--method", f"retrieve-and-play={server_url}", "--tasks", TASK.name,
            "--episodes", "1", "--seed", "3", "--max-steps", "15", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert code == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results) == ["methods"]
    cell = results["methods"]["retrieve-and-play"][TASK.name]
    assert set(cell) == {"episodes", "successes", "waypoints"}
    assert cell["episodes"] == 1 and cell["successes"] in (0, 1)
    assert set(cell["waypoints"]) == set(TASK.waypoints)
    assert (tmp_path / "results.png").stat().st_size > 5_000
    assert "retrieve-and-play" in (tmp_path / "results.md").read_text()
    [config] = json.loads((tmp_path / "evaluate.json").read_text())["runs"]
    assert config["seed"] == 3 and "--episodes 1" in config["command"]


def test_merge_adds_cells_and_replaces_only_the_same_method_and_task() -> None:
    old = {"ricl": {"a": {"episodes": 10, "successes": 1, "waypoints": {}}}}
    new = {
        "ricl": {"b": {"episodes": 10, "successes": 2, "waypoints": {}}},
        "base": {"a": {"episodes": 10, "successes": 0, "waypoints": {}}},
    }
    merged = evaluate.merge_results(old, new)
    assert merged["ricl"]["a"]["successes"] == 1 and merged["ricl"]["b"]["successes"] == 2
    assert merged["base"]["a"]["successes"] == 0
    assert list(old["ricl"]) == ["a"]  # the inputs are not modified
    again = evaluate.merge_results(merged, {"ricl": {"a": {"episodes": 10, "successes": 7}}})
    assert again["ricl"]["a"]["successes"] == 7


def test_stacked_fractions_are_monotone() -> None:
    cell = {"episodes": 10, "successes": 2, "waypoints": {"a": 8, "b": 5, "c": 6, "d": 2}}
    segments = evaluate.stacked_fractions(cell, ["a", "b", "c", "d"])
    assert segments == pytest.approx([0.2, 0.4, 0.0, 0.2])
    assert sum(segments) <= 1.0


def test_replot_draws_many_tasks_in_rows_and_refuses_an_empty_folder(tmp_path: Path) -> None:
    import imageio.v3 as iio

    cells = {
        f"task-{i}": {"episodes": 10, "successes": i, "waypoints": {"reached": 9, "placed": i}}
        for i in range(8)
    }
    (tmp_path / "results.json").write_text(json.dumps({"methods": {"base": cells}}))
    assert evaluate.main(["--replot", "--out", str(tmp_path)]) == 0
    height, width = iio.imread(tmp_path / "results.png").shape[:2]
    assert height > width / 2  # two rows of at most PLOT_COLUMNS panels, not one long strip
    assert "task-7" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit, match="holds no results"):
        evaluate.main(["--replot", "--out", str(tmp_path / "nothing")])


def test_collect_stopped_by_sigterm_takes_its_worker_processes_with_it(tmp_path: Path) -> None:
    """A driver stops its commands with SIGTERM; collect's spawned workers used to outlive it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    command = [sys.executable, "-m", "sim_client.collect", "--task", TASK.name, "--demos", "50",
               "--workers", "2", "--out", str(tmp_path)]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    process = subprocess.Popen(command, env=env, stderr=subprocess.DEVNULL)

    def workers() -> list[int]:
        children = Path(f"/proc/{process.pid}/task/{process.pid}/children")
        return [int(p) for p in children.read_text().split()] if children.is_file() else []

    deadline = time.monotonic() + 120
    while len(workers()) < 3 and time.monotonic() < deadline:  # 2 workers + resource tracker
        time.sleep(0.2)
    spawned = workers()
    assert len(spawned) >= 3, "collect never started its workers"
    time.sleep(2)  # episodes under way
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=120) == 128 + signal.SIGTERM
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{pid}").exists() for pid in spawned) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = [pid for pid in spawned if Path(f"/proc/{pid}").exists()]
    assert not alive, f"workers left running: {alive}"
