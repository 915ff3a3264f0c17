"""LeRobotDataset import (v2.1 and v3.0): `ricl upload` against the in-process server.

The datasets are written here, as LeRobot's layouts describe (tests/lerobot_datasets.py),
one of them AV1-encoded when PyAV can encode AV1. Imported steps are compared with the
source arrays through the server's own demo files; every refusal is checked to name the
episode and to leave nothing on the server.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import served_by
from fastapi.testclient import TestClient
from lerobot_datasets import (
    CAMERA_KEYS,
    SourceEpisode,
    av,
    av1_encoder,
    build_dataset,
    write_video,
)

from client import cli, lerobot, schema
from client.contract import DemoLimits
from client.rest import RestClient
from server.settings import Settings

TASK = "pick-block"
CODEC_TOLERANCE = 6.0  # mean absolute difference per pixel (of 255) after encode + decode


@pytest.fixture
def demo_limits() -> DemoLimits | None:
    return None  # the server's


@pytest.fixture
def upload(client: TestClient, monkeypatch: pytest.MonkeyPatch, demo_limits: DemoLimits | None):  # type: ignore[no-untyped-def]
    """`ricl upload --task TASK ROOT ...` served by the in-process app; returns the exit code."""

    def make_client(base_url: str, api_key: str | None = None, timeout_s: float = 60):  # type: ignore[no-untyped-def]
        transport = served_by(client)
        return RestClient(
            base_url, api_key, timeout_s, transport=transport, demo_limits=demo_limits
        )

    monkeypatch.setattr(cli, "RestClient", make_client)

    def run(root: Path, *options: str) -> int:
        argv = ["--server", "http://ricl.test", "upload", "--task", TASK, str(root)]
        return cli.main([*argv, "--no-progress", *options])

    return run


def stored_demos(settings: Settings) -> list[dict[str, np.ndarray]]:
    """The task's demos as the server stored them (demo.npz of each demo directory)."""
    root = settings.data_dir / "tasks" / TASK / "demos"
    demos = []
    for path in sorted(root.glob("demo-*/demo.npz")):
        with np.load(path, allow_pickle=False) as npz:
            demos.append({key: npz[key] for key in npz.files})
    return demos


def task_exists(client: TestClient) -> bool:
    return client.get(f"/v1/tasks/{TASK}").status_code == 200


def check_vectors(demo: dict[str, np.ndarray], source: SourceEpisode, stored: bool = False) -> None:
    """State and actions as sent (our keys) or as the store keeps them ('state', 'actions')."""
    state, actions = ("state", "actions") if stored else (schema.STATE, schema.ACTIONS)
    np.testing.assert_allclose(demo[state], source.state, atol=1e-6)
    np.testing.assert_allclose(demo[actions], source.actions, atol=1e-6)


def encoder(name: str) -> str:
    if name == "av1":
        return av1_encoder()
    try:
        av.codec.Codec(name, "w")
    except Exception:  # UnknownCodecError
        pytest.skip(f"PyAV cannot encode {name} here")
    return name


@pytest.mark.parametrize(
    ("version", "codec"), [("v2.1", "libx264"), ("v3.0", "av1"), ("v2.1", "libx265")]
)
def test_load_episode_matches_the_source(tmp_path: Path, version: str, codec: str) -> None:
    """Every step's three images (within codec tolerance, and nearer their own source frame
    than any other step's), state and action; v3.0 spans two files per camera. AV1 when
    PyAV encodes it here (else H.264), H.264 and HEVC."""
    codec = encoder(codec)
    sources = build_dataset(tmp_path / "ds", version, codec=codec)
    plan = lerobot.plan_import(tmp_path / "ds")
    assert plan.cameras == dict(zip(schema.CAMERAS, CAMERA_KEYS, strict=True))
    assert [e.index for e in plan.episodes] == [0, 1, 2]
    for episode, source in zip(plan.episodes, sources, strict=True):
        demo = lerobot.load_episode(plan, episode)
        check_vectors(demo, source)
        assert demo[schema.PROMPT] == source.task
        for image_key, camera_key in zip(schema.IMAGE_KEYS, CAMERA_KEYS, strict=True):
            images, expected = demo[image_key].astype(float), source.frames[camera_key]
            assert images.shape == expected.shape
            errors = np.abs(images[:, None] - expected[None].astype(float)).mean(axis=(2, 3, 4))
            assert errors.diagonal().max() < CODEC_TOLERANCE
            assert (errors.argmin(axis=1) == np.arange(len(expected))).all()


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_upload_imports_episodes_as_demos(
    upload, settings, client: TestClient, tmp_path: Path, version: str, capsys
) -> None:  # type: ignore[no-untyped-def]
    sources = build_dataset(tmp_path / "ds", version)
    assert upload(tmp_path / "ds", "--episodes", "1:3") == 0
    out = capsys.readouterr().out
    assert f"top={CAMERA_KEYS[0]}, side={CAMERA_KEYS[1]}, wrist={CAMERA_KEYS[2]}" in out
    assert client.get(f"/v1/tasks/{TASK}").json()["prompt"] == sources[1].task
    demos = stored_demos(settings)
    assert len(demos) == 2
    for demo, source in zip(demos, sources[1:], strict=True):
        check_vectors(demo, source, stored=True)


def test_cameras_named_on_the_command_line(upload, settings, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A two-camera dataset needs a third named; reusing one of its features is allowed."""
    build_dataset(tmp_path / "ds", "v3.0", lengths=(9,), cameras=2)
    assert upload(tmp_path / "ds", "--camera", f"wrist={CAMERA_KEYS[1]}") == 0
    assert f"top={CAMERA_KEYS[0]}, side={CAMERA_KEYS[1]}, wrist={CAMERA_KEYS[1]}" in (
        capsys.readouterr().out
    )
    assert len(stored_demos(settings)) == 1


def refused(upload, root: Path, capsys, *options: str) -> str:  # type: ignore[no-untyped-def]
    assert upload(root, *options) == 1
    return capsys.readouterr().err


def test_state_of_the_wrong_size_is_refused(upload, client, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    build_dataset(tmp_path / "ds", "v2.1", state_dim=6)
    err = refused(upload, tmp_path / "ds", capsys)
    assert "episode 0" in err and "6 values per step" in err and "state_dim is 8" in err
    assert "--state-key" in err
    assert not task_exists(client)


def test_actions_of_the_wrong_size_are_refused(upload, client, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    build_dataset(tmp_path / "ds", "v3.0", action_dim=7)
    err = refused(upload, tmp_path / "ds", capsys)
    assert "episode 0" in err and "7 values per step" in err and "--action-key" in err
    assert not task_exists(client)


def test_missing_camera_is_refused(upload, client, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    build_dataset(tmp_path / "ds", "v2.1", cameras=2)
    err = refused(upload, tmp_path / "ds", capsys)
    assert "episode 0" in err and "no video for the wrist camera" in err
    assert "--camera wrist=" in err
    assert not task_exists(client)


def test_fewer_frames_than_rows_is_refused_and_rolled_back(
    upload, settings, client, tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    """Episode 2's wrist video loses its last frame: episodes 0 and 1 went up first and are
    removed again, with the task the import created."""
    sources = build_dataset(tmp_path / "ds", "v2.1")
    path = tmp_path / "ds" / f"videos/chunk-000/{CAMERA_KEYS[2]}/episode_000002.mp4"
    write_video(path, sources[2].frames[CAMERA_KEYS[2]][:-1], "libx264")
    err = refused(upload, tmp_path / "ds", capsys)
    assert "episode 2: camera wrist" in err and "10 frames" in err and "11 rows" in err
    assert "deleted task" in err
    assert not task_exists(client) and stored_demos(settings) == []


def test_undecodable_video_is_refused_and_an_existing_task_keeps_its_demos(
    upload, client, tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    """A task that existed keeps exactly the demos it had: the import's own are removed."""
    build_dataset(tmp_path / "first", "v3.0", lengths=(8,))
    assert upload(tmp_path / "first") == 0
    before = client.get(f"/v1/tasks/{TASK}/demos").json()["demos"]
    build_dataset(tmp_path / "ds", "v3.0", episodes_per_file=1)
    path = tmp_path / "ds" / f"videos/{CAMERA_KEYS[0]}/chunk-000/file-002.mp4"
    path.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    err = refused(upload, tmp_path / "ds", capsys)
    assert "episode 2: camera top" in err and "cannot decode" in err and "re-encode" in err
    assert "removed the 2 demo(s)" in err
    assert client.get(f"/v1/tasks/{TASK}/demos").json()["demos"] == before


@pytest.mark.parametrize("demo_limits", [DemoLimits(max_steps=12)])
def test_an_episode_over_the_step_limit_is_named(upload, client, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    build_dataset(tmp_path / "ds", "v2.1", lengths=(10, 14))
    err = refused(upload, tmp_path / "ds", capsys)
    assert "14 steps; the limit is 12" in err and "while importing episode 1" in err
    assert not task_exists(client)


def test_image_features_are_named_when_a_camera_is_missing(tmp_path: Path) -> None:
    build_dataset(tmp_path / "ds", "v3.0", lengths=(5,), cameras=2)
    info_path = tmp_path / "ds" / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.images.hand"] = {"dtype": "image", "shape": [64, 64, 3]}
    info_path.write_text(json.dumps(info))
    with pytest.raises(
        lerobot.DatasetError, match=r"image features \['observation\.images\.hand'\]"
    ):
        lerobot.plan_import(tmp_path / "ds")


def test_rows_missing_from_the_parquet_are_refused(tmp_path: Path) -> None:
    """v3.0: episode 1's rows are fewer than dataset_to_index - dataset_from_index."""
    pq = pytest.importorskip("pyarrow.parquet")
    build_dataset(tmp_path / "ds", "v3.0")
    path = tmp_path / "ds" / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)
    plan = lerobot.plan_import(tmp_path / "ds")
    with pytest.raises(lerobot.DatasetError, match=r"episode 1: .* 17 rows .* says 18"):
        lerobot.load_episode(plan, plan.episodes[1])


def test_bad_options_are_refused(tmp_path: Path) -> None:
    build_dataset(tmp_path / "ds", "v2.1", lengths=(6, 6))
    with pytest.raises(lerobot.DatasetError, match="no episode in that range"):
        lerobot.plan_import(tmp_path / "ds", episodes="5:9")
    with pytest.raises(lerobot.DatasetError, match="use A:B"):
        lerobot.plan_import(tmp_path / "ds", episodes="one:two")
    with pytest.raises(lerobot.DatasetError, match=r"no video feature 'observation\.images\.x'"):
        lerobot.plan_import(tmp_path / "ds", cameras={"top": "observation.images.x"})
    with pytest.raises(lerobot.DatasetError, match="no state feature 'joints'"):
        lerobot.plan_import(tmp_path / "ds", state_key="joints")
    (tmp_path / "ds" / "videos/chunk-000" / CAMERA_KEYS[1] / "episode_000001.mp4").unlink()
    with pytest.raises(lerobot.DatasetError, match=r"episode 1: .* is missing"):
        lerobot.plan_import(tmp_path / "ds")


def test_camera_guess_by_feature_name() -> None:
    keys = ["observation.images.wrist_left", "observation.images.front", "observation.images.side"]
    assert lerobot.guess_cameras(keys) == {"top": keys[1], "side": keys[2], "wrist": keys[0]}
    assert lerobot.guess_cameras(["a", "b"]) == {"top": "a", "side": "b"}
