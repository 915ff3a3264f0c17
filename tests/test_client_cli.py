"""The `ricl` CLI against the in-memory fake API (the real server is in test_client_server.py)."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from client import cli, schema
from client.demos import save_demo, write_task_file
from client.rest import RestClient
from tests.test_client_demos import ricl_npz
from tests.test_client_rest import FakeApi, tiny_demo


@pytest.fixture
def api(monkeypatch: pytest.MonkeyPatch) -> FakeApi:
    fake = FakeApi()
    seen: dict = {}

    def make_client(base_url: str, api_key: str | None = None, timeout_s: float = 60):  # type: ignore[no-untyped-def]
        seen.update(base_url=base_url, api_key=api_key)
        return RestClient(base_url, api_key, timeout_s, transport=httpx.MockTransport(fake))

    monkeypatch.setattr(cli, "RestClient", make_client)
    fake.seen = seen  # type: ignore[attr-defined]
    return fake


def run(*argv: str) -> int:
    return cli.main(["--server", "http://ricl.test", *argv])


def test_server_and_key_from_environment(api: FakeApi, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("RICL_SERVER", "http://robot-server:9000")
    monkeypatch.setenv("RICL_API_KEY", "k")
    assert cli.main(["info"]) == 0
    assert api.seen == {"base_url": "http://robot-server:9000", "api_key": "k"}  # type: ignore[attr-defined]
    assert json.loads(capsys.readouterr().out)["policy"] == "fake"


def test_task_commands(api: FakeApi, capsys) -> None:  # type: ignore[no-untyped-def]
    assert run("tasks") == 0
    assert "no tasks" in capsys.readouterr().out
    assert run("task", "create", "stack-cubes", "--prompt", "stack the cubes") == 0
    assert api.tasks["stack-cubes"]["prompt"] == "stack the cubes"
    capsys.readouterr()
    assert run("task", "show", "stack-cubes") == 0
    assert json.loads(capsys.readouterr().out)["prompt"] == "stack the cubes"
    assert run("tasks") == 0
    out = capsys.readouterr().out
    assert "TASK" in out and "stack-cubes" in out and "stack the cubes" in out
    assert run("task", "delete", "stack-cubes") == 0
    assert "stack-cubes" not in api.tasks


def test_missing_task_is_a_clear_error_and_exit_1(api: FakeApi, capsys) -> None:  # type: ignore[no-untyped-def]
    assert run("task", "show", "ghost") == 1
    err = capsys.readouterr().err
    assert "HTTP 404" in err and "no task 'ghost'" in err


def test_usage_error_exits_2(api: FakeApi) -> None:
    with pytest.raises(SystemExit) as exit_info:
        run("task", "create", "x")  # --prompt is required
    assert exit_info.value.code == 2


def test_upload_our_layout_creates_task_from_task_json(
    api: FakeApi, tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    task_dir = tmp_path / "stack-cubes"
    write_task_file(task_dir, "stack-cubes", "stack the cubes")
    for i in range(3):
        save_demo(task_dir / f"demo_{i:04d}.npz", tiny_demo(steps=4 + i, seed=i))
    assert run("upload", "--task", "stack-cubes", str(task_dir), "--no-progress") == 0
    assert api.tasks["stack-cubes"]["prompt"] == "stack the cubes"
    assert [d["steps"] for d in api.demos["stack-cubes"]] == [4, 5, 6]  # sorted order
    assert {d["content_type"] for d in api.demos["stack-cubes"]} == {"application/x-npz"}
    out = capsys.readouterr().out
    assert "created task stack-cubes" in out and "uploaded 3 demo(s), 15 steps" in out
    # DIR may also be the root holding <task_id>/; an existing task is reused, not recreated.
    assert run("upload", "--task", "stack-cubes", str(tmp_path), "--no-progress") == 0
    assert len(api.demos["stack-cubes"]) == 6
    assert [r.method for r in api.requests].count("PUT") == 1


def test_upload_needs_a_prompt_for_a_new_task(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    save_demo(tmp_path / "t" / "demo_0000.npz", tiny_demo())
    assert run("upload", "--task", "t", str(tmp_path / "t"), "--no-progress") == 1
    assert "pass --prompt" in capsys.readouterr().err
    assert api.demos == {}
    assert run("upload", "--task", "t", str(tmp_path / "t"), "--prompt", "p", "--no-progress") == 0
    assert len(api.demos["t"]) == 1


def test_upload_checks_every_demo_before_uploading(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    task_dir = tmp_path / "t"
    write_task_file(task_dir, "t", "p")
    save_demo(task_dir / "demo_0000.npz", tiny_demo())
    bad = tiny_demo()
    np.savez(task_dir / "demo_0001.npz", **{**bad, schema.ACTIONS: bad[schema.ACTIONS][:, :6]})
    assert run("upload", "--task", "t", str(task_dir), "--no-progress") == 1
    err = capsys.readouterr().err
    assert "demo_0001.npz" in err and "actions must have shape (T, 8)" in err
    assert api.requests == []  # nothing was created or sent


def test_upload_empty_dir_explains_layout(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "t").mkdir()
    assert run("upload", "--task", "t", str(tmp_path / "t"), "--prompt", "p") == 1
    assert "no demo_*.npz" in capsys.readouterr().err


def test_upload_ricl_layout(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    group = tmp_path / "2025-03-09_pick_up_the_bowl"
    ricl_npz(group / "ep1", steps=3, seed=1)
    ricl_npz(group / "ep0", steps=2, seed=0)
    args = ("upload", "--task", "pick-bowl", str(group), "--ricl-layout", "--no-progress")
    assert run(*args) == 0
    assert api.tasks["pick-bowl"]["prompt"] == "pick up the bowl"
    demos = api.demos["pick-bowl"]
    assert [d["steps"] for d in demos] == [2, 3]
    assert all(d["content_type"] == "application/msgpack" for d in demos)
    assert demos[0]["keys"] == sorted([*schema.DEMO_KEYS, schema.PROMPT])


def test_demo_commands_and_infer(api: FakeApi, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    path = save_demo(tmp_path / "demo_0000.npz", tiny_demo())
    assert run("upload", "--task", "t", str(tmp_path), "--prompt", "p", "--no-progress") == 0
    capsys.readouterr()
    assert run("demos", "t") == 0
    assert "demo-000001" in capsys.readouterr().out
    assert run("infer", "--task", "t", "--npz", str(path), "--step", "2") == 0
    result = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(result["actions"][0], tiny_demo()[schema.STATE][2], atol=1e-4)
    assert run("infer", "--task", "t", "--npz", str(path), "--step", "99") == 1
    assert "out of range" in capsys.readouterr().err
    assert run("demo", "delete", "t", "demo-000001") == 0
    assert api.demos["t"] == []
