"""Small LeRobotDatasets written on the fly, v2.1 or v3.0, as LeRobot's published layouts
describe them (meta/info.json, the data_path / video_path templates, meta/episodes.jsonl or
meta/episodes/chunk-000/file-000.parquet): pyarrow for the parquet, PyAV for the videos.

``build_dataset`` returns the source arrays per episode, to compare an import against.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

CAMERA_KEYS = (
    "observation.images.cam_high",
    "observation.images.cam_left",
    "observation.images.cam_wrist",
)
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SIZE = 64
FPS = 15


def av1_encoder() -> str:
    """AV1 (LeRobot's default codec) when PyAV can encode it here, else H.264."""
    try:
        av.codec.Codec("libsvtav1", "w")
        return "libsvtav1"
    except Exception:  # av.codec.codec.UnknownCodecError
        return "libx264"


@dataclass
class SourceEpisode:
    index: int
    task: str
    state: np.ndarray  # (T, state_dim) float32
    actions: np.ndarray  # (T, action_dim) float32
    frames: dict[str, np.ndarray] = field(default_factory=dict)  # camera key -> (T, H, W, 3)


def frame(episode: int, camera: int, step: int) -> np.ndarray:
    """A smooth image (codecs keep it) whose bright square moves with the step."""
    image = np.zeros((SIZE, SIZE, 3), np.uint8)
    image[..., 0] = np.linspace(30, 220, SIZE, dtype=np.uint8)[None, :]
    image[..., 1] = 40 + 50 * camera
    image[..., 2] = 30 + 40 * episode
    row, col = 4 + (3 * step) % (SIZE - 20), 8 + 12 * camera
    image[row : row + 14, col : col + 14] = 250
    return image


def make_episodes(
    lengths: list[int], state_dim: int, action_dim: int, cameras: int
) -> list[SourceEpisode]:
    rng = np.random.default_rng(7)
    episodes = []
    for index, steps in enumerate(lengths):
        episode = SourceEpisode(
            index=index,
            task=f"pick up block {index % 2}",
            state=rng.uniform(-1, 1, (steps, state_dim)).astype(np.float32),
            actions=rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32),
        )
        for c, key in enumerate(CAMERA_KEYS[:cameras]):
            episode.frames[key] = np.stack([frame(index, c, t) for t in range(steps)])
        episodes.append(episode)
    return episodes


def write_video(path: Path, frames: np.ndarray, codec: str, fps: int = FPS) -> None:
    """Frames at pts k (time base 1/fps): frame k's time is k / fps; a keyframe every 2."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps, options={"crf": "18", "g": "2"})
        stream.width, stream.height, stream.pix_fmt = SIZE, SIZE, "yuv420p"
        for k, image in enumerate(frames):
            video_frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            video_frame.pts = k
            container.mux(stream.encode(video_frame))
        container.mux(stream.encode())


def _features(state_dim: int, action_dim: int, cameras: int, codec: str) -> dict:
    video = {
        "video.fps": FPS,
        "video.codec": "av1" if "av1" in codec else "h264",
        "video.pix_fmt": "yuv420p",
    }
    features = {
        key: {
            "dtype": "video",
            "shape": [SIZE, SIZE, 3],
            "names": ["height", "width", "channels"],
            "info": video,
        }
        for key in CAMERA_KEYS[:cameras]
    }
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    for key in ("timestamp",):
        features[key] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


def _info(version: str, episodes: list[SourceEpisode], features: dict) -> dict:
    v3 = version == "v3.0"
    return {
        "codebase_version": version,
        "robot_type": "franka",
        "total_episodes": len(episodes),
        "total_frames": sum(len(e.actions) for e in episodes),
        "total_tasks": len({e.task for e in episodes}),
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": V30_DATA if v3 else V21_DATA,
        "video_path": V30_VIDEO if v3 else V21_VIDEO,
        "features": features,
        **(
            {"data_files_size_in_mb": 100, "video_files_size_in_mb": 500}
            if v3
            else {"total_chunks": 1}
        ),
    }


def _rows(episodes: list[SourceEpisode], tasks: list[str], first_index: int) -> pa.Table:
    state, action, timestamp, frame_index, episode_index, index, task_index = ([] for _ in range(7))
    for episode in episodes:
        steps = len(episode.actions)
        state += list(episode.state)
        action += list(episode.actions)
        timestamp += [k / FPS for k in range(steps)]
        frame_index += list(range(steps))
        episode_index += [episode.index] * steps
        task_index += [tasks.index(episode.task)] * steps
    index = list(range(first_index, first_index + len(frame_index)))
    return pa.table(
        {
            "observation.state": pa.array([s.tolist() for s in state], pa.list_(pa.float32())),
            "action": pa.array([a.tolist() for a in action], pa.list_(pa.float32())),
            "timestamp": pa.array(timestamp, pa.float32()),
            "frame_index": pa.array(frame_index, pa.int64()),
            "episode_index": pa.array(episode_index, pa.int64()),
            "index": pa.array(index, pa.int64()),
            "task_index": pa.array(task_index, pa.int64()),
        }
    )


def build_dataset(
    root: Path,
    version: str,
    lengths: tuple[int, ...] = (14, 18, 11),
    codec: str = "libx264",
    state_dim: int = 8,
    action_dim: int = 8,
    cameras: int = 3,
    episodes_per_file: int = 2,
) -> list[SourceEpisode]:
    """Write a dataset of ``version`` ('v2.1' or 'v3.0') under ``root``; its episodes."""
    episodes = make_episodes(list(lengths), state_dim, action_dim, cameras)
    tasks = sorted({e.task for e in episodes})
    (root / "meta").mkdir(parents=True, exist_ok=True)
    info = _info(version, episodes, _features(state_dim, action_dim, cameras, codec))
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    if version == "v2.1":
        _write_v21(root, episodes, tasks, codec)
    else:
        _write_v30(root, episodes, tasks, codec, episodes_per_file)
    return episodes


def _write_v21(root: Path, episodes: list[SourceEpisode], tasks: list[str], codec: str) -> None:
    first = 0
    lines = []
    for episode in episodes:
        fields = {"episode_chunk": 0, "episode_index": episode.index}
        path = root / V21_DATA.format(**fields)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_rows([episode], tasks, first), path)
        first += len(episode.actions)
        for key, frames in episode.frames.items():
            write_video(root / V21_VIDEO.format(**fields, video_key=key), frames, codec)
        lines.append(
            {
                "episode_index": episode.index,
                "tasks": [episode.task],
                "length": len(episode.actions),
            }
        )
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(json.dumps(line) + "\n" for line in lines)
    )
    task_lines = [{"task_index": i, "task": task} for i, task in enumerate(tasks)]
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps(line) + "\n" for line in task_lines)
    )


def _write_v30(
    root: Path, episodes: list[SourceEpisode], tasks: list[str], codec: str, per_file: int
) -> None:
    meta: list[dict] = []
    first = 0
    for file_index, start in enumerate(range(0, len(episodes), per_file)):
        group = episodes[start : start + per_file]
        where = {"chunk_index": 0, "file_index": file_index}
        path = root / V30_DATA.format(**where)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_rows(group, tasks, first), path)
        offsets = np.cumsum([0, *(len(e.actions) for e in group)])
        for key in group[0].frames:
            frames = np.concatenate([e.frames[key] for e in group])
            write_video(root / V30_VIDEO.format(**where, video_key=key), frames, codec)
        for k, episode in enumerate(group):
            steps = len(episode.actions)
            row = {
                "episode_index": episode.index,
                "tasks": [episode.task],
                "length": steps,
                "data/chunk_index": 0,
                "data/file_index": file_index,
                "dataset_from_index": first,
                "dataset_to_index": first + steps,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for key in episode.frames:
                row[f"videos/{key}/chunk_index"] = 0
                row[f"videos/{key}/file_index"] = file_index
                row[f"videos/{key}/from_timestamp"] = offsets[k] / FPS
                row[f"videos/{key}/to_timestamp"] = offsets[k + 1] / FPS
            meta.append(row)
            first += steps
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(meta), path)
    pq.write_table(
        pa.table({"task_index": list(range(len(tasks))), "task": tasks}),
        root / "meta" / "tasks.parquet",
    )
