"""LeRobotDataset roots (v2.1 and v3.0) read as demos of our format, with pyarrow and PyAV.

No ``lerobot`` package (it pins torch and numpy versions this project cannot take):
pyarrow reads the parquet, PyAV (FFmpeg) decodes the videos; both come with the
``datasets`` extra (``pip install -e '.[datasets]'``; scripts/setup.sh installs it).

Both layouts keep ``meta/info.json``: ``codebase_version``, ``fps``, ``features`` (name ->
dtype, shape; cameras are ``dtype: video``), ``chunks_size`` and the ``data_path`` and
``video_path`` templates.

* v2.1: one parquet and one mp4 per episode,
  ``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`` and
  ``videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4``
  (chunk = episode_index // chunks_size); ``meta/episodes.jsonl`` lists each episode's
  ``episode_index``, ``tasks`` and ``length``. A frame's time in its video is the row's
  ``timestamp``.
* v3.0: many episodes per file, ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``
  and ``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4``;
  ``meta/episodes/chunk-*/file-*.parquet`` has a row per episode with ``tasks``, ``length``,
  ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``, ``dataset_to_index``
  (its rows' global ``index`` range) and per camera ``videos/<key>/chunk_index``,
  ``file_index``, ``from_timestamp`` and ``to_timestamp``. A frame's time in the video file
  is ``from_timestamp`` + the row's ``timestamp``.

Rows are matched to decoded frames by that time within ``tolerance_s`` (LeRobot's own
default, 1e-4 s). Videos are decoded forward from the keyframe before the episode's
first frame, in whatever codec PyAV's FFmpeg decodes (AV1, H.264, HEVC, ...). Every
refusal is a DatasetError that names the episode and the fix.
"""

from __future__ import annotations

import json
import os
from bisect import bisect_left
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from client.contract import DemoError
from client.schema import ACTION_DIM, ACTIONS, CAMERAS, IMAGE_KEYS, PROMPT, STATE, STATE_DIM

INFO_FILE = Path("meta") / "info.json"
DEFAULT_STATE_KEY = "observation.state"
DEFAULT_ACTION_KEY = "action"
DEFAULT_TOLERANCE_S = 1e-4  # LeRobotDataset's tolerance_s
VERSIONS = ("v2", "v3")  # v2.0 / v2.1 share the per-episode layout
# Words in a camera feature's name that suggest which of our cameras it is, in priority order.
CAMERA_HINTS = {
    "wrist": ("wrist", "hand", "gripper", "eye_in_hand"),
    "top": ("top", "high", "overhead", "front", "exterior_image_1", "exterior_1", "cam_1", "main"),
    "side": ("side", "right", "left", "low", "exterior_image_2", "exterior_2", "cam_2", "third"),
}
INSTALL_HINT = "install the datasets extra: pip install -e '.[datasets]' (pyarrow and av)"


class DatasetError(DemoError):
    """A LeRobotDataset (or an episode of it) that cannot become demos; says what and how."""


@dataclass(frozen=True)
class VideoSpan:
    """Where one camera's frames of one episode are: a file and a time range in it."""

    path: Path
    from_s: float = 0.0
    to_s: float | None = None  # None: to the end of the file (v2.1)


@dataclass(frozen=True)
class EpisodeRef:
    index: int
    length: int
    tasks: tuple[str, ...]
    data_path: Path
    videos: Mapping[str, VideoSpan]
    index_range: tuple[int, int] | None = None  # v3.0: dataset_from_index, dataset_to_index


@dataclass(frozen=True)
class Dataset:
    root: Path
    version: str
    fps: float
    features: Mapping[str, Mapping[str, Any]]
    episodes: tuple[EpisodeRef, ...]

    @property
    def video_keys(self) -> list[str]:
        return _video_keys(self.features)


@dataclass(frozen=True)
class ImportPlan:
    """What an import will read: the dataset, which features, which episodes."""

    dataset: Dataset
    cameras: Mapping[str, str]  # our camera -> the dataset's video feature
    state_key: str
    action_key: str
    episodes: tuple[EpisodeRef, ...]
    tolerance_s: float = DEFAULT_TOLERANCE_S


# -- reading the layout ---------------------------------------------------------------------


def is_lerobot_root(path: str | os.PathLike) -> bool:
    return (Path(path) / INFO_FILE).is_file()


def open_dataset(root: str | os.PathLike) -> Dataset:
    """A LeRobotDataset root's metadata and its episodes (nothing decoded yet)."""
    root = Path(root)
    info = _read_info(root)
    version = str(info.get("codebase_version", ""))
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise DatasetError(f"{root / INFO_FILE}: no 'features' map; is this a LeRobotDataset?")
    if version.startswith("v2"):
        episodes = _episodes_v2(root, info)
    elif version.startswith("v3"):
        episodes = _episodes_v3(root, info)
    else:
        raise DatasetError(
            f"{root / INFO_FILE}: codebase_version {version!r} is not supported; v2.1 and v3.0 "
            "are (convert older datasets with lerobot's conversion scripts)"
        )
    fps = info.get("fps")
    if not isinstance(fps, int | float) or fps <= 0:
        raise DatasetError(f"{root / INFO_FILE}: 'fps' must be a positive number, got {fps!r}")
    return Dataset(root, version, float(fps), features, tuple(episodes))


def _read_info(root: Path) -> dict[str, Any]:
    path = root / INFO_FILE
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{root}: no {INFO_FILE}; not a LeRobotDataset root") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: must hold a JSON object")
    for key in ("data_path", "features"):
        if key not in info:
            raise DatasetError(f"{path}: missing {key!r}; is this a LeRobotDataset root?")
    return info


def _episodes_v2(root: Path, info: Mapping[str, Any]) -> list[EpisodeRef]:
    path = root / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise DatasetError(f"{root}: a {info['codebase_version']} dataset needs {path}")
    chunks_size = int(info.get("chunks_size", 1000))
    video_keys = _video_keys(info["features"])
    episodes = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            index, length = int(row["episode_index"]), int(row["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(
                f"{path}:{number}: each line must be a JSON object with 'episode_index' and "
                f"'length' ({exc})"
            ) from exc
        fields = {"episode_chunk": index // chunks_size, "episode_index": index}
        videos = {
            key: VideoSpan(root / _fill(info, "video_path", **fields, video_key=key))
            for key in video_keys
        }
        tasks = tuple(str(t) for t in row.get("tasks") or ())
        episodes.append(
            EpisodeRef(index, length, tasks, root / _fill(info, "data_path", **fields), videos)
        )
    return sorted(episodes, key=lambda e: e.index)


def _episodes_v3(root: Path, info: Mapping[str, Any]) -> list[EpisodeRef]:
    pq = _pyarrow_parquet()
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(
            f"{root}: a {info['codebase_version']} dataset needs "
            "meta/episodes/chunk-*/file-*.parquet (one row per episode)"
        )
    video_keys = _video_keys(info["features"])
    episodes = []
    for path in files:
        try:  # the per-episode statistics (stats/...) are not needed
            columns = [c for c in pq.read_schema(path).names if not c.startswith("stats/")]
            rows = pq.read_table(path, columns=columns).to_pylist()
        except Exception as exc:  # pyarrow's ArrowInvalid, OSError, ...
            raise DatasetError(
                f"{path}: not a readable parquet file ({exc}); re-download it"
            ) from exc
        episodes += [_episode_v3(root, info, path, row, video_keys) for row in rows]
    return sorted(episodes, key=lambda e: e.index)


def _video_keys(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    return [key for key, spec in features.items() if spec.get("dtype") == "video"]


def _episode_v3(
    root: Path, info: Mapping[str, Any], source: Path, row: Mapping[str, Any], video_keys: list[str]
) -> EpisodeRef:
    try:
        index = int(row["episode_index"])
        data = {
            "chunk_index": int(row["data/chunk_index"]),
            "file_index": int(row["data/file_index"]),
        }
        videos = {}
        for key in video_keys:
            prefix = f"videos/{key}/"
            where = {n: int(row[prefix + n]) for n in ("chunk_index", "file_index")}
            videos[key] = VideoSpan(
                root / _fill(info, "video_path", video_key=key, **where),
                float(row[prefix + "from_timestamp"]),
                float(row[prefix + "to_timestamp"]),
            )
        index_range = (int(row["dataset_from_index"]), int(row["dataset_to_index"]))
        length = int(row["length"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(
            f"{source}: episode row {row.get('episode_index')!r} lacks {exc}; a v3.0 episodes "
            "file has episode_index, length, data/chunk_index, data/file_index, "
            "dataset_from_index, dataset_to_index and videos/<key>/{chunk_index, file_index, "
            "from_timestamp, to_timestamp}"
        ) from exc
    tasks = tuple(str(t) for t in row.get("tasks") or ())
    data_path = root / _fill(info, "data_path", **data)
    return EpisodeRef(index, length, tasks, data_path, videos, index_range)


def _fill(info: Mapping[str, Any], template_key: str, **fields: Any) -> str:
    template = info.get(template_key)
    if not isinstance(template, str):
        raise DatasetError(f"meta/info.json: {template_key!r} must be a path template")
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as exc:
        raise DatasetError(
            f"meta/info.json: cannot fill {template_key} {template!r} with {sorted(fields)} ({exc})"
        ) from exc


# -- planning: everything checked before the first episode is decoded -----------------------


def guess_cameras(video_keys: Sequence[str]) -> dict[str, str]:
    """Our cameras -> video features, by the words in the feature names (some may be left out)."""
    chosen: dict[str, str] = {}
    for camera in ("wrist", "top", "side"):
        for hint in CAMERA_HINTS[camera]:
            match = next(
                (k for k in video_keys if hint in k.lower() and k not in chosen.values()), None
            )
            if match is not None:
                chosen[camera] = match
                break
    leftover = [k for k in video_keys if k not in chosen.values()]
    for camera in CAMERAS:
        if camera not in chosen and leftover:
            chosen[camera] = leftover.pop(0)
    return {camera: chosen[camera] for camera in CAMERAS if camera in chosen}


def plan_import(
    root: str | os.PathLike,
    cameras: Mapping[str, str] | None = None,
    state_key: str = DEFAULT_STATE_KEY,
    action_key: str = DEFAULT_ACTION_KEY,
    episodes: str | None = None,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
) -> ImportPlan:
    """Open the dataset and check what can be checked without decoding: cameras, sizes
    (against the server's ``state_dim`` / ``action_dim``), the episode range, the files."""
    dataset = open_dataset(root)
    chosen = _resolve_cameras(dataset, cameras or {})
    first = dataset.episodes[0].index if dataset.episodes else 0
    _check_vector_feature(dataset, state_key, state_dim, "state", "--state-key", first)
    _check_vector_feature(dataset, action_key, action_dim, "action", "--action-key", first)
    selected = select_episodes(dataset, episodes)
    for episode in selected:
        _check_files(dataset, episode, chosen)
    return ImportPlan(dataset, chosen, state_key, action_key, selected, tolerance_s)


def _resolve_cameras(dataset: Dataset, overrides: Mapping[str, str]) -> dict[str, str]:
    unknown = sorted(set(overrides) - set(CAMERAS))
    if unknown:
        raise DatasetError(f"--camera {unknown[0]}=...: our cameras are {list(CAMERAS)}")
    videos = dataset.video_keys
    for camera, key in overrides.items():
        if key not in videos:
            raise DatasetError(
                f"--camera {camera}={key}: {dataset.root} has no video feature {key!r}; "
                f"its video features are {videos}" + _image_feature_hint(dataset)
            )
    # Guess first among the features not named, then among all (a feature may serve twice).
    unnamed = guess_cameras([k for k in videos if k not in overrides.values()])
    chosen = {**guess_cameras(videos), **unnamed, **overrides}
    missing = [camera for camera in CAMERAS if camera not in chosen]
    if missing:
        first = dataset.episodes[0].index if dataset.episodes else 0
        raise DatasetError(
            f"episode {first} (and every episode of {dataset.root}): no video for the "
            f"{' and '.join(missing)} camera; the dataset's video features are {videos}. "
            f"The server wants {list(CAMERAS)}: name one for each, reusing a feature if "
            f"you have fewer, e.g. --camera {missing[0]}={videos[0] if videos else 'KEY'}"
            + _image_feature_hint(dataset)
        )
    return {camera: chosen[camera] for camera in CAMERAS}


def _image_feature_hint(dataset: Dataset) -> str:
    images = [k for k, spec in dataset.features.items() if spec.get("dtype") == "image"]
    if not images:
        return ""
    return (
        f". Its image features {images} (frames stored in the parquet) are not read: "
        "encode them as videos (LeRobot's video=True datasets) to import them"
    )


def _check_vector_feature(
    dataset: Dataset, key: str, dim: int, what: str, option: str, episode: int
) -> None:
    spec = dataset.features.get(key)
    if spec is None:
        vectors = [k for k, s in dataset.features.items() if s.get("dtype") != "video"]
        raise DatasetError(
            f"episode {episode} (and every episode): no {what} feature {key!r} in "
            f"{dataset.root / INFO_FILE}; its features are {vectors}: pass {option} KEY"
        )
    size = int(np.prod(spec.get("shape") or [1]))
    if size != dim:
        raise DatasetError(
            f"episode {episode} (and every episode): {what} {key!r} has {size} values per "
            f"step (shape {spec.get('shape')}), the server's {what}_dim is {dim} (7 joints + "
            f"gripper): pass {option} naming a {dim}-value feature, or convert the dataset's "
            f"{what} to {dim} values (pad or map the joints) before importing"
        )


def select_episodes(dataset: Dataset, spec: str | None) -> tuple[EpisodeRef, ...]:
    """Episodes whose index is in ``A:B`` (B excluded; either end may be left out)."""
    if not dataset.episodes:
        raise DatasetError(f"{dataset.root}: the dataset lists no episodes")
    if spec is None:
        return dataset.episodes
    start_text, sep, stop_text = spec.partition(":")
    try:
        start = int(start_text) if start_text else None
        stop = (
            (int(stop_text) if stop_text else None)
            if sep
            else (start + 1 if start is not None else None)
        )
    except ValueError:
        raise DatasetError(
            f"--episodes {spec!r}: use A:B (episode indices, B excluded), A: or :B"
        ) from None
    chosen = tuple(
        e
        for e in dataset.episodes
        if (start is None or e.index >= start) and (stop is None or e.index < stop)
    )
    if not chosen:
        indices = [e.index for e in dataset.episodes]
        raise DatasetError(
            f"--episodes {spec}: no episode in that range; the dataset has episodes "
            f"{indices[0]}..{indices[-1]}"
        )
    return chosen


def _check_files(dataset: Dataset, episode: EpisodeRef, cameras: Mapping[str, str]) -> None:
    paths = [episode.data_path, *(episode.videos[key].path for key in set(cameras.values()))]
    for path in paths:
        if not path.is_file():
            raise DatasetError(
                f"episode {episode.index}: {path} is missing; download the whole dataset "
                f"(every file info.json's templates name) or leave the episode out with --episodes"
            )


# -- one episode ------------------------------------------------------------------------------


def load_episode(plan: ImportPlan, episode: EpisodeRef) -> dict[str, Any]:
    """One episode as a demo of our format (images decoded, state and actions (T, 8))."""
    rows = _episode_rows(plan, episode)
    timestamps = np.asarray(rows.column("timestamp").to_numpy(), np.float64).reshape(-1)
    demo: dict[str, Any] = {
        STATE: _vectors(rows, plan.state_key, episode),
        ACTIONS: _vectors(rows, plan.action_key, episode),
    }
    for camera, image_key in zip(CAMERAS, IMAGE_KEYS, strict=True):
        feature = plan.cameras[camera]
        demo[image_key] = decode_frames(
            episode.videos[feature],
            timestamps,
            plan.tolerance_s,
            f"episode {episode.index}: camera {camera} ({feature})",
        )
    if episode.tasks:
        demo[PROMPT] = episode.tasks[0]
    return demo


def _episode_rows(plan: ImportPlan, episode: EpisodeRef) -> Any:
    """The episode's rows of its data file (a pyarrow Table), in frame order, counted."""
    pq = _pyarrow_parquet()
    columns = [plan.state_key, plan.action_key, "timestamp", "frame_index"]
    try:
        table = pq.read_table(
            episode.data_path, columns=columns, filters=[("episode_index", "=", episode.index)]
        )
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, KeyError, ...
        raise DatasetError(
            f"episode {episode.index}: cannot read {columns} from {episode.data_path} ({exc}); "
            "check the file is complete and holds those columns"
        ) from exc
    expected = episode.length
    if episode.index_range is not None:
        expected = episode.index_range[1] - episode.index_range[0]
    if table.num_rows == 0 or table.num_rows != expected:
        raise DatasetError(
            f"episode {episode.index}: {episode.data_path} holds {table.num_rows} rows of it, "
            f"the episode metadata says {expected}; the dataset is inconsistent: re-export it, "
            "or leave the episode out with --episodes"
        )
    return table.sort_by("frame_index")


def _vectors(table: Any, key: str, episode: EpisodeRef) -> np.ndarray:
    """A (T, n) float32 array from a column of lists (or of numbers: n = 1)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = table.column(key).combine_chunks()
    if not pa.types.is_list(column.type) and not pa.types.is_fixed_size_list(column.type):
        return np.asarray(column.to_numpy(zero_copy_only=False), np.float32).reshape(-1, 1)
    sizes = set(pc.list_value_length(column).to_pylist())
    if len(sizes) != 1:
        raise DatasetError(
            f"episode {episode.index}: {key} has rows of {sorted(sizes, key=str)} values; every "
            "row must hold the same number: fix or drop the episode (--episodes)"
        )
    values = np.asarray(column.flatten().to_numpy(zero_copy_only=False), np.float32)
    return values.reshape(len(column), -1)


# -- video ------------------------------------------------------------------------------------


def decode_frames(
    span: VideoSpan, timestamps: np.ndarray, tolerance_s: float, label: str
) -> np.ndarray:
    """The (T, H, W, 3) uint8 frames at ``span.from_s + timestamps`` of ``span.path``."""
    decoded = _decode_span(span, tolerance_s, label)
    if len(decoded) != len(timestamps):
        raise DatasetError(
            f"{label}: {span.path} has {len(decoded)} frames in the episode's span "
            f"[{span.from_s:.4f}, {'end' if span.to_s is None else f'{span.to_s:.4f}'}) s, "
            f"the parquet has {len(timestamps)} rows; the video and the data disagree: "
            "re-encode the episode's video from its frames, or leave it out with --episodes"
        )
    times = [t for t, _ in decoded]
    frames = []
    for wanted in span.from_s + timestamps:
        nearest = _nearest(times, float(wanted))
        if abs(times[nearest] - wanted) > tolerance_s:
            raise DatasetError(
                f"{label}: no frame of {span.path} at {wanted:.4f} s (nearest "
                f"{times[nearest]:.4f} s, tolerance {tolerance_s} s); the rows' timestamps and "
                "the video's frame times "
                "disagree: check the dataset's fps, or pass a larger --tolerance-s"
            )
        frames.append(decoded[nearest][1])
    return np.stack(frames)


def _nearest(times: list[float], value: float) -> int:
    i = bisect_left(times, value)
    if i == 0:
        return 0
    if i == len(times):
        return len(times) - 1
    return i if times[i] - value < value - times[i - 1] else i - 1


def _decode_span(span: VideoSpan, tolerance_s: float, label: str) -> list[tuple[float, np.ndarray]]:
    """(time, rgb frame) of every frame in [from_s, to_s), decoded forward from the keyframe
    at or before from_s."""
    av = _pyav()
    start, stop = span.from_s - tolerance_s, None if span.to_s is None else span.to_s - tolerance_s
    frames: list[tuple[float, np.ndarray]] = []
    try:
        with av.open(str(span.path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{label}: {span.path} has no video stream; re-encode it")
            stream = container.streams.video[0]
            if span.from_s > 0 and stream.time_base is not None:
                container.seek(int(span.from_s / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                time = float(frame.time) if frame.time is not None else None
                if time is None or time < start:
                    continue
                if stop is not None and time >= stop:
                    break
                frames.append((time, frame.to_ndarray(format="rgb24")))
    except DatasetError:
        raise
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise DatasetError(
            f"{label}: cannot decode {span.path} ({type(exc).__name__}: {exc}); FFmpeg here "
            "decodes AV1, H.264 and HEVC: check the file is complete, or re-encode it "
            "(ffmpeg -i IN -c:v libx264 -pix_fmt yuv420p OUT)"
        ) from exc
    return frames


def _pyarrow_parquet():  # type: ignore[no-untyped-def]
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise DatasetError(f"reading a LeRobotDataset needs pyarrow: {INSTALL_HINT}") from None
    return pq


def _pyav():  # type: ignore[no-untyped-def]
    try:
        import av
    except ImportError:
        raise DatasetError(
            f"decoding a LeRobotDataset's videos needs PyAV: {INSTALL_HINT}"
        ) from None
    return av
