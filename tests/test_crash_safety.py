"""SIGKILL the real server while demos stream in; after each restart nothing acknowledged is lost.

The server runs as `python -m uvicorn server.app:app` in a child process (the way
it is deployed). Uploader threads send small demos; at a seeded random moment the
process is killed with SIGKILL (no cleanup, no atexit) and restarted. Then:

- every demo whose upload got a 201 is listed, with its steps, and its stored
  state and actions (demo.npz, read with allow_pickle=False) equal what was sent;
- every listed demo is complete on disk (meta.json, demo.npz, features.npy load),
  the server lists exactly the complete demos on disk, no staging leftovers stay;
- a demo stored but not acknowledged (killed between rename and reply) is one of
  the demos that was sent, intact;
- inference still works.
"""

from __future__ import annotations

import itertools
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from live_server import server_process

from client import schema
from client.wire import packb, unpackb

REPO_ROOT = Path(__file__).resolve().parent.parent
TASK = "crash"
STEPS, SIZE = 8, 48
MSGPACK = {"content-type": "application/msgpack"}
UVICORN = [sys.executable, "-m", "uvicorn", "server.app:app", "--host", "127.0.0.1"]
DEMO_DIR_RE = re.compile(r"^demo-\d{6}$")


def crash_server(data_dir: Path, log: Path):
    return server_process(
        {
            "RICL_DATA_DIR": str(data_dir),
            "RICL_POLICY": "retrieve-and-play",
            "RICL_ENCODER": TEST_ENCODER,
            "RICL_API_KEYS": "",
            "OMP_NUM_THREADS": "1",  # two shared cores: keep torch to one thread
        },
        startup_timeout_s=90,
        log_path=log,
    )


class Uploads:
    """What was sent (by seed) and what the server acknowledged (demo id -> seed)."""

    def __init__(self) -> None:
        self.seeds = itertools.count(1000)
        self.lock = threading.Lock()
        self.sent: set[int] = set()
        self.acked: dict[str, int] = {}
        self.refused: list[str] = []

    def run(self, url: str, stop: threading.Event) -> None:
        with httpx.Client(timeout=30) as http:
            while not stop.is_set():
                with self.lock:
                    seed = next(self.seeds)
                    self.sent.add(seed)
                body = packb(make_demo(steps=STEPS, size=SIZE, seed=seed))
                try:
                    response = http.post(
                        f"{url}/v1/tasks/{TASK}/demos", content=body, headers=MSGPACK
                    )
                except httpx.HTTPError:
                    return  # the server is gone: killed mid-request
                if response.status_code != 201:
                    self.refused.append(f"{response.status_code} {response.text}")
                    return
                reply = response.json()
                assert reply["steps"] == STEPS
                with self.lock:
                    assert reply["demo_id"] not in self.acked, "a demo id was handed out twice"
                    self.acked[reply["demo_id"]] = seed


def upload_and_kill(url: str, process: subprocess.Popen, uploads: Uploads, delay_s: float) -> None:
    stop = threading.Event()
    threads = [threading.Thread(target=uploads.run, args=(url, stop)) for _ in range(2)]
    for thread in threads:
        thread.start()
    time.sleep(delay_s)
    process.kill()  # SIGKILL: no shutdown handlers run
    process.wait(timeout=30)
    stop.set()
    for thread in threads:
        thread.join(timeout=60)
        assert not thread.is_alive()


def complete_demo_dirs(data_dir: Path) -> dict[str, Path]:
    demos_dir = data_dir / "tasks" / TASK / "demos"
    return {
        p.name: p
        for p in demos_dir.iterdir()
        if DEMO_DIR_RE.match(p.name) and (p / "meta.json").exists()
    }


def check_store(url: str, data_dir: Path, uploads: Uploads) -> int:
    """The checks after a restart; returns the number of demos listed."""
    listed = httpx.get(f"{url}/v1/tasks/{TASK}/demos").json()["demos"]
    listed_ids = {d["demo_id"] for d in listed}
    assert len(listed_ids) == len(listed)
    assert all(d["steps"] == STEPS for d in listed), listed
    missing = set(uploads.acked) - listed_ids
    assert not missing, f"acknowledged demos lost after SIGKILL: {sorted(missing)}"

    task_dir = data_dir / "tasks" / TASK
    on_disk = complete_demo_dirs(data_dir)
    assert set(on_disk) == listed_ids, "the server must list exactly the complete demos on disk"
    leftovers = [p.name for p in (task_dir / "demos").iterdir() if p.name not in on_disk]
    assert leftovers == [], f"incomplete or stray entries in demos/: {leftovers}"
    assert list(task_dir.glob(".staging-*")) == [], "staging leftovers survive a restart"

    for demo_id, path in on_disk.items():
        meta = json.loads((path / "meta.json").read_text())
        assert meta["steps"] == STEPS
        features = np.load(path / "features.npy", allow_pickle=False)
        assert features.shape[0] == STEPS and features.ndim == 3  # (T, tokens, dim): the top camera
        assert np.isfinite(features).all()
        with np.load(path / "demo.npz", allow_pickle=False) as npz:
            state, actions = npz["state"], npz["actions"]
            for camera in ("top", "side", "wrist"):
                assert npz[f"{camera}_image"].shape[0] == STEPS
        # Stored but killed before the reply: it must still be one of the demos sent.
        acked = uploads.acked.get(demo_id)
        candidates = [acked] if acked is not None else sorted(uploads.sent)
        assert any(
            np.array_equal(state, (sent := make_demo(STEPS, SIZE, seed))[schema.STATE])
            and np.array_equal(actions, sent[schema.ACTIONS])
            for seed in candidates
        ), f"{demo_id}: stored state/actions match no demo that was sent"
    return len(listed)


def check_inference(url: str) -> None:
    obs = observation_from(make_demo(STEPS, SIZE, seed=1000), 3)
    response = httpx.post(
        f"{url}/v1/tasks/{TASK}/infer", content=packb(obs), headers=MSGPACK, timeout=30
    )
    assert response.status_code == 200, response.text
    reply = unpackb(response.content)
    assert reply["actions"].shape == (15, 8) and np.isfinite(reply["actions"]).all()
    assert reply["neighbours"], "retrieval found no neighbours after restart"


def run_kills(tmp_path: Path, kills: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    data_dir, log = tmp_path / "data", tmp_path / "server.log"
    uploads = Uploads()
    with crash_server(data_dir, log) as (url, process):
        response = httpx.put(f"{url}/v1/tasks/{TASK}", json={"prompt": "survive the crash"})
        assert response.status_code == 200
        upload_and_kill(url, process, uploads, delay_s=float(rng.uniform(0.3, 1.5)))
    for round_ in range(1, kills + 1):
        with crash_server(data_dir, log) as (url, process):
            stored = check_store(url, data_dir, uploads)
            if round_ < kills:
                upload_and_kill(url, process, uploads, delay_s=float(rng.uniform(0.05, 1.5)))
            else:
                check_inference(url)
    assert uploads.refused == [], uploads.refused
    assert len(uploads.acked) >= 1, "no upload finished before the kills: nothing was tested"
    assert stored >= len(uploads.acked)


def test_sigkill_during_uploads_loses_nothing_acknowledged(tmp_path: Path) -> None:
    run_kills(tmp_path, kills=2, seed=6)


@pytest.mark.slow
def test_sigkill_during_uploads_many_times(tmp_path: Path) -> None:
    run_kills(tmp_path, kills=10, seed=7)


def test_damaged_files_do_not_stop_start_up(tmp_path: Path) -> None:
    """A corrupt features.npy, a garbage task.json, a demo dir without meta.json: the server
    starts, serves everything else, moves the damage aside, and the ids work again."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path, policy="retrieve-and-play", encoder=TEST_ENCODER)
    demo = packb(make_demo(STEPS, SIZE, seed=1))
    with TestClient(create_app(settings)) as client:
        for task in ("cube", "other", "broken"):
            client.put(f"/v1/tasks/{task}", json={"prompt": task})
        for task in ("cube", "cube", "other"):
            assert client.post(f"/v1/tasks/{task}/demos", content=demo, headers=MSGPACK).is_success
    tasks = tmp_path / "tasks"
    (tasks / "cube/demos/demo-000002/features.npy").write_bytes(b"\x93NUMPY garbage")
    (tasks / "broken/task.json").write_text("{not json")
    (tasks / "other/demos/demo-000002").mkdir()  # incomplete: no meta.json
    (tasks / "other/demos/demo-000002/demo.npz").write_bytes(b"partial")

    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        listed = {t["task_id"]: t["num_demos"] for t in client.get("/v1/tasks").json()["tasks"]}
        assert listed == {"cube": 1, "other": 1}
        # Uploads go on with no rename onto a leftover directory. Ids the server handed out
        # are never reused (cube's demo-000002 was acknowledged); other's was never issued.
        for task, expected in (("cube", "demo-000003"), ("other", "demo-000002")):
            response = client.post(f"/v1/tasks/{task}/demos", content=demo, headers=MSGPACK)
            assert response.status_code == 201, response.text
            assert response.json()["demo_id"] == expected
        assert client.put("/v1/tasks/broken", json={"prompt": "again"}).status_code == 200
        obs = packb(observation_from(make_demo(STEPS, SIZE, seed=1), 2))
        assert client.post("/v1/tasks/cube/infer", content=obs, headers=MSGPACK).is_success
    # Kept for inspection, outside anything the server loads.
    assert len(list(tasks.glob(".corrupt-broken-*"))) == 1
    assert len(list((tasks / "cube/demos").glob(".corrupt-demo-000002-*"))) == 1
    assert len(list((tasks / "other/demos").glob(".corrupt-demo-000002-*"))) == 1
