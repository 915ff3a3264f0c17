"""Per-task retrieval buffers on disk, with an in-memory snapshot per task for queries.

Writers (task and demo changes) take the task's lock, write to disk atomically
(staging directory + rename), then swap in a new immutable ``TaskBuffer``.
Readers take whatever buffer is current: the old one or the new one, never a
half-built one. See docs/DESIGN.md for the layout.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import threading
import time
import uuid
import zipfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from client.contract import task_id_problem
from client.schema import (
    CAMERAS,
    DEMO_ID_RE,
    HORIZON,
    STATE_DIM,
    is_demo_id,
    is_task_id,
    numbered_demo_id,
)
from retrieval_store.demo import Demo, action_chunk, unfinished_steps
from retrieval_store.encoder import (
    ImageEncoder,
    StepEncoder,
    embed_in_batches,
    retrieval_cameras,
)
from retrieval_store.images import resize_batch_with_pad
from retrieval_store.index import CANDIDATES, Hit, StepIndex

log = logging.getLogger("ricl.store")

STAGING_PREFIX = ".staging-"
TRASH_PREFIX = ".trash-"
CORRUPT_PREFIX = ".corrupt-"  # unreadable tasks/demos moved aside at start-up, never loaded
STORE_JSON = "store.json"  # store-wide: the demo-number high-water mark of deleted tasks
# What reading a damaged task.json, meta.json, demo.npz or features.npy raises.
_LOAD_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile)
# OSErrors that say the machine is short of something (or forbids it), not that data is damaged.
RESOURCE_ERRNOS = frozenset(
    {errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOSPC, errno.EDQUOT, errno.EAGAIN}
    | {errno.EACCES, errno.EPERM}
)


class StoreError(Exception):
    """Base of the store's errors; messages are meant for the API's users."""


class TaskNotFound(StoreError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "task not found"


class DemoNotFound(StoreError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "demo not found"


class InvalidTaskId(StoreError, ValueError):
    pass


class StoreFull(StoreError):
    pass


class StoreUnavailable(StoreError):
    """The machine is out of a resource (file descriptors, memory, disk) or forbids access:
    nothing is wrong with the data or the request; retry once the operator has fixed it."""


class IdempotencyConflict(StoreError):
    """An Idempotency-Key already used for a different upload body."""


def is_resource_error(exc: BaseException) -> bool:
    return isinstance(exc, MemoryError) or (
        isinstance(exc, OSError) and exc.errno in RESOURCE_ERRNOS
    )


def _unavailable(exc: BaseException, doing: str) -> StoreUnavailable:
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
    hint = {
        errno.EMFILE: "raise the open-file limit (ulimit -n)",
        errno.ENFILE: "the system's open-file table is full",
        errno.ENOSPC: "free disk space under RICL_DATA_DIR",
        errno.EDQUOT: "raise the disk quota of RICL_DATA_DIR",
        errno.EACCES: "check the permissions of RICL_DATA_DIR",
        errno.EPERM: "check the permissions of RICL_DATA_DIR",
    }.get(getattr(exc, "errno", None), "free memory or retry later")
    return StoreUnavailable(f"{doing} failed: {reason}; the data is intact: {hint}, then retry")


# A state-weighted query re-ranks this many image-nearest steps: the index's own rerank width.
STATE_CANDIDATES = CANDIDATES
JOINTS = slice(0, STATE_DIM - 1)  # the state's arm joint positions (its last: the gripper)


@dataclass(frozen=True)
class TaskInfo:
    task_id: str
    prompt: str
    description: str
    created_at: float
    next_demo: int = 1  # demo ids are never reused, even after a delete
    # Which life of this task id: an upload commits only into the one it started against.
    incarnation: str = ""


@dataclass(frozen=True)
class StoredDemo:
    demo_id: str
    created_at: float
    state: np.ndarray  # (T, 8) float32
    actions: np.ndarray  # (T, 8) float32
    # (T, tokens, dim) float16: the top camera's, in memory (no file descriptor per demo)
    features: np.ndarray
    policy_features: np.ndarray | None = None  # (T, cameras, dim) float16, the policy's own
    idempotency_key: str | None = None  # the client's key for the upload that stored it
    body_digest: str = ""  # sha256 of that upload's body: a reused key must send the same body

    @property
    def steps(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class Neighbour:
    """One retrieved demo step; lists of them are nearest first."""

    demo_id: str
    step: int
    distance: float  # L2 between top-image retrieval embeddings
    actions: np.ndarray  # (horizon, 8) chunk from `step`, padded as RICL pads it
    state: np.ndarray  # (8,)
    features: np.ndarray  # (tokens, dim) float32: the top camera's retrieval features
    prompt: str
    policy_features: np.ndarray | None = None  # (cameras, dim): the policy's own, if it has any


@dataclass(frozen=True)
class TaskBuffer:
    """An immutable snapshot of one task: its demos and the index over their top images."""

    info: TaskInfo
    demos: tuple[StoredDemo, ...]
    index: StepIndex
    horizon: int

    @property
    def num_steps(self) -> int:
        return sum(d.steps for d in self.demos)

    def find_upload(self, idempotency_key: str) -> StoredDemo | None:
        return next((d for d in self.demos if d.idempotency_key == idempotency_key), None)

    def query(
        self,
        embeddings: np.ndarray,
        k: int,
        states: np.ndarray | None = None,
        state_weight: float = 0.0,
    ) -> list[list[Neighbour]]:
        """k nearest demo steps for each (N, D) retrieval embedding, nearest first.

        With ``state_weight`` > 0 and the queries' (N, 8) ``states``, the STATE_CANDIDATES
        nearest by image are ranked by image distance + state_weight x the L2 distance
        between the arm's joint positions and the step's: a step that looks alike from the
        hand with the arm somewhere else loses out. A neighbour's ``distance`` stays the
        image distance (what interpolation and d_max read)."""
        if state_weight <= 0 or states is None:
            return [
                [self._neighbour(hit.demo, hit.step, hit.distance) for hit in hits]
                for hits in self.index.search(embeddings, k)
            ]
        wide = self.index.search(embeddings, max(k, STATE_CANDIDATES))
        return [
            self._ranked_with_state(hits, np.asarray(state, np.float32), k, state_weight)
            for hits, state in zip(wide, states, strict=True)
        ]

    def _ranked_with_state(
        self, hits: list[Hit], state: np.ndarray, k: int, state_weight: float
    ) -> list[Neighbour]:
        arm = np.stack([self.demos[hit.demo].state[hit.step, JOINTS] for hit in hits])
        apart = np.linalg.norm(arm - state[JOINTS], axis=1)
        scores = np.array([hit.distance for hit in hits]) + state_weight * apart
        return [
            self._neighbour(hits[i].demo, hits[i].step, hits[i].distance)
            for i in np.argsort(scores, kind="stable")[:k]
        ]

    def _neighbour(self, demo_pos: int, step: int, distance: float) -> Neighbour:
        demo = self.demos[demo_pos]
        return Neighbour(
            demo_id=demo.demo_id,
            step=step,
            distance=distance,
            actions=action_chunk(demo.actions, step, self.horizon),
            state=demo.state[step].copy(),
            features=np.asarray(demo.features[step], dtype=np.float32),
            prompt=self.info.prompt,
            policy_features=(None if demo.policy_features is None else demo.policy_features[step]),
        )


def _build_buffer(
    info: TaskInfo,
    demos: tuple[StoredDemo, ...],
    horizon: int,
    previous: TaskBuffer | None = None,
    index_finished: bool = True,
) -> TaskBuffer:
    """A new snapshot over ``demos``; the demos ``previous`` indexed are not projected again.
    The index re-ranks from the demos' own float16 features (views, not copies). Without
    ``index_finished`` it holds only each demo's ``unfinished_steps`` (its leading steps),
    so a step number in the index is still the step in the demo."""
    indexed = [d.steps if index_finished else unfinished_steps(d.actions) for d in demos]
    embeddings = [d.features[:n].reshape(n, -1) for d, n in zip(demos, indexed, strict=True)]
    index = StepIndex(embeddings, previous=previous.index if previous else None)
    return TaskBuffer(info, demos, index, horizon)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _write_json_atomic(path: Path, payload: dict) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    _write_file(tmp, json.dumps(payload, indent=2).encode())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, array, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


# zlib level 1 instead of savez_compressed's 6: on sim frames measured ~2.6x faster to write
# for ~30 % more disk (ratio 3.6 vs 4.8), and the write is on the upload's critical path.
IMAGE_COMPRESS_LEVEL = 1


def _write_demo_arrays(path: Path, images: dict[str, np.ndarray], demo: Demo) -> None:
    """demo.npz (as np.load reads it): state, actions and each camera's frames, fsynced."""
    arrays = {"state": demo.state, "actions": demo.actions} | {
        f"{c}_image": images[c] for c in CAMERAS
    }
    with open(path, "wb") as f:
        with zipfile.ZipFile(
            f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=IMAGE_COMPRESS_LEVEL
        ) as archive:
            for name, array in arrays.items():
                with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def validate_task_id(task_id: str) -> str:
    problem = task_id_problem(task_id)
    if problem is not None:
        raise InvalidTaskId(problem)
    return task_id


class _TaskLocks:
    """One lock per task id, kept only while someone holds or waits for it: ids that
    callers merely name (a DELETE of a random id) leave nothing behind."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[str, tuple[threading.Lock, int]] = {}  # id -> (lock, users)

    def __len__(self) -> int:
        return len(self._locks)

    @contextmanager
    def hold(self, task_id: str) -> Iterator[None]:
        with self._guard:
            lock, users = self._locks.get(task_id, (threading.Lock(), 0))
            self._locks[task_id] = (lock, users + 1)
        try:
            with lock:
                yield
        finally:
            with self._guard:
                users = self._locks[task_id][1] - 1
                if users:
                    self._locks[task_id] = (lock, users)
                else:
                    del self._locks[task_id]


class RetrievalStore:
    """All tasks under ``root``; thread-safe. ``load()`` before use."""

    def __init__(
        self,
        root: Path,
        encoder: ImageEncoder,
        horizon: int = HORIZON,
        max_tasks: int = 1000,
        encode_batch: int = 16,
        policy_encoder: StepEncoder | None = None,
        index_finished: bool = True,
    ) -> None:
        """``encoder`` gives the retrieval features (top camera); ``policy_encoder``, when
        the policy has one, the per-step features a retrieved group carries;
        ``index_finished``: whether the index holds the steps after each demo's last
        release (``retrieval_store.demo.unfinished_steps``)."""
        self.root = Path(root)
        self.tasks_dir = self.root / "tasks"
        self.encoder = encoder
        self.policy_encoder = policy_encoder
        self.horizon = horizon
        self.index_finished = index_finished
        self.max_tasks = max_tasks
        self.encode_batch = encode_batch
        self._buffers: dict[str, TaskBuffer] = {}
        self._task_locks = _TaskLocks()
        self._counter_lock = threading.Lock()
        # The first demo number a new task gets: past every deleted task's, so a task id
        # deleted and created again never hands out a demo id it handed out before.
        self._demo_high_water = 1

    # ---- loading -------------------------------------------------------------------------

    def load(self) -> None:
        """Read every task from disk, dropping leftovers of interrupted writes."""
        self.tasks_dir.mkdir(parents=True, exist_ok=True)
        self._demo_high_water = self._read_high_water()
        for entry in sorted(self.tasks_dir.iterdir()):
            if entry.name.startswith((STAGING_PREFIX, TRASH_PREFIX)):
                shutil.rmtree(entry, ignore_errors=True)
                continue
            if not entry.is_dir() or not is_task_id(entry.name):
                continue
            if not (entry / "task.json").exists():
                _quarantine(entry, "no task.json")
                continue
            try:
                self._buffers[entry.name] = self._load_task(entry)
            except _LOAD_ERRORS as exc:
                if is_resource_error(exc):  # never quarantine good data for want of a resource
                    raise _unavailable(exc, f"loading task {entry.name}") from exc
                _quarantine(entry, f"unreadable task.json ({exc})")
        log.info("loaded %d tasks from %s", len(self._buffers), self.tasks_dir)

    def _load_task(self, task_dir: Path) -> TaskBuffer:
        meta = json.loads((task_dir / "task.json").read_text())
        info = TaskInfo(
            task_dir.name,
            meta["prompt"],
            meta.get("description", ""),
            meta.get("created_at", 0.0),
            incarnation=str(meta.get("incarnation") or uuid.uuid4().hex),
        )
        demos_dir = task_dir / "demos"
        demos_dir.mkdir(exist_ok=True)
        for leftover in task_dir.glob(f"{STAGING_PREFIX}*"):
            shutil.rmtree(leftover, ignore_errors=True)
        for leftover in demos_dir.glob(f"{TRASH_PREFIX}*"):
            shutil.rmtree(leftover, ignore_errors=True)
        demos: list[StoredDemo] = []
        for demo_dir in sorted(p for p in demos_dir.iterdir() if is_demo_id(p.name)):
            try:
                stored = self._load_demo(demo_dir)
            except _LOAD_ERRORS as exc:
                if is_resource_error(exc):
                    raise _unavailable(exc, f"loading {demo_dir}") from exc
                _quarantine(demo_dir, f"unreadable demo ({exc})")
                continue
            if stored is None:
                _quarantine(demo_dir, "incomplete (no meta.json)")
            else:
                demos.append(stored)
        # A crash between a demo's rename and the counter's update leaves the counter behind.
        newest = max((_demo_number(d.demo_id) for d in demos), default=0)
        info = replace(info, next_demo=max(int(meta.get("next_demo", 1)), newest + 1))
        return self._build(info, tuple(demos))

    def _load_demo(self, demo_dir: Path) -> StoredDemo | None:
        meta_path = demo_dir / "meta.json"
        if not meta_path.exists():
            return None
        meta = json.loads(meta_path.read_text())
        with np.load(demo_dir / "demo.npz", allow_pickle=False) as npz:
            state, actions = npz["state"], npz["actions"]
            if meta.get("encoder_id") != self.encoder.encoder_id:
                log.info("re-embedding %s for encoder %s", demo_dir, self.encoder.encoder_id)
                frames = {
                    camera: resize_batch_with_pad(npz[f"{camera}_image"], self.encoder.image_size)
                    for camera in retrieval_cameras(self.encoder)
                }
                features = self._embed(frames, demo_dir.name)
                meta = self._replace(demo_dir, "features", features, meta, "encoder_id")
            policy_id = self.policy_encoder.encoder_id if self.policy_encoder else None
            if policy_id and meta.get("policy_encoder_id") != policy_id:
                log.info("computing %s's policy features (%s)", demo_dir, policy_id)
                policy = self._policy_features([npz[f"{c}_image"] for c in CAMERAS], actions)
                meta = self._replace(demo_dir, "policy_features", policy, meta, "policy_encoder_id")
        # Read into memory, not memory-mapped: a mapping holds a file descriptor per demo.
        features = np.load(demo_dir / "features.npy", allow_pickle=False)
        if features.ndim == 4:  # written before v3: every camera's; retrieval reads the top's
            features = np.ascontiguousarray(features[:, CAMERAS.index("top")])
            meta = self._replace(demo_dir, "features", features, meta, "encoder_id")
        if len(features) != len(actions) or len(state) != len(actions):
            raise ValueError(f"features {features.shape} do not fit {len(actions)} steps")
        policy = None
        if self.policy_encoder is not None:
            policy = np.load(demo_dir / "policy_features.npy", allow_pickle=False)
            if len(policy) != len(actions):
                raise ValueError(f"policy features {policy.shape} do not fit {len(actions)} steps")
        created = meta.get("created_at", 0.0)
        return StoredDemo(
            demo_dir.name,
            created,
            state,
            actions,
            features,
            policy,
            meta.get("idempotency_key"),
            meta.get("body_digest", ""),
        )

    def _read_high_water(self) -> int:
        path = self.root / STORE_JSON
        try:
            return max(1, int(json.loads(path.read_text())["demo_high_water"]))
        except FileNotFoundError:
            return 1
        except _LOAD_ERRORS as exc:
            if is_resource_error(exc):
                raise _unavailable(exc, f"reading {path}") from exc
            log.error("%s unreadable (%s); demo ids of re-created tasks may repeat", path, exc)
            return 1

    def _raise_high_water(self, next_demo: int) -> None:
        """Persisted before a task goes, so a crash right after cannot forget it."""
        with self._counter_lock:
            if next_demo > self._demo_high_water:
                _write_json_atomic(self.root / STORE_JSON, {"demo_high_water": next_demo})
                self._demo_high_water = next_demo

    def _replace(
        self, demo_dir: Path, name: str, array: np.ndarray, meta: dict, id_key: str
    ) -> dict:
        """Swap in ``name``.npy atomically, then record the encoder that made it."""
        tmp = demo_dir / f".{name}.{uuid.uuid4().hex}.tmp"
        _save_npy(tmp, array)
        os.replace(tmp, demo_dir / f"{name}.npy")
        encoder = self.encoder if id_key == "encoder_id" else self.policy_encoder
        assert encoder is not None
        meta = {**meta, id_key: encoder.encoder_id}
        _write_json_atomic(demo_dir / "meta.json", meta)
        return meta

    # ---- reading -------------------------------------------------------------------------

    def task_ids(self) -> list[str]:
        return sorted(self._buffers)

    def buffers(self) -> Iterator[TaskBuffer]:
        for task_id in self.task_ids():
            buffer = self._buffers.get(task_id)
            if buffer is not None:
                yield buffer

    def get(self, task_id: str) -> TaskBuffer:
        buffer = self._buffers.get(task_id)
        if buffer is None:
            raise TaskNotFound(f"unknown task {task_id!r}; create it with PUT /v1/tasks/{task_id}")
        return buffer

    def find_by_prompt(self, prompt: str) -> list[str]:
        wanted = _normalise_prompt(prompt)
        return [
            b.info.task_id for b in self.buffers() if _normalise_prompt(b.info.prompt) == wanted
        ]

    def demo_file(self, task_id: str, demo_id: str) -> Path:
        """The stored demo.npz (images at the encoder's size: `{camera}_image`, state,
        actions) of a demo of the current buffer."""
        if not any(d.demo_id == demo_id for d in self.get(task_id).demos):
            raise DemoNotFound(
                f"task {task_id!r} has no demo {demo_id!r}; GET /v1/tasks/{task_id}/demos "
                "lists its demos"
            )
        return self.tasks_dir / task_id / "demos" / demo_id / "demo.npz"

    def demo_images(self, task_id: str, demo_id: str, camera: str) -> np.ndarray:
        """(T, S, S, 3) stored frames of one camera, read from disk."""
        with np.load(self.demo_file(task_id, demo_id), allow_pickle=False) as npz:
            return npz[f"{camera}_image"]

    # ---- writing -------------------------------------------------------------------------

    def _lock(self, task_id: str) -> AbstractContextManager[None]:
        return self._task_locks.hold(task_id)

    def put_task(self, task_id: str, prompt: str, description: str = "") -> TaskBuffer:
        """Create a task, or change the prompt/description of an existing one."""
        validate_task_id(task_id)
        with self._lock(task_id), _as_unavailable(f"writing task {task_id!r}"):
            existing = self._buffers.get(task_id)
            if existing is None and len(self._buffers) >= self.max_tasks:
                raise StoreFull(
                    f"the server holds {self.max_tasks} tasks, its limit; "
                    "delete one or raise RICL_MAX_TASKS"
                )
            if existing is not None:
                info = replace(existing.info, prompt=prompt, description=description)
            else:
                info = TaskInfo(
                    task_id,
                    prompt,
                    description,
                    time.time(),
                    self._demo_high_water,
                    uuid.uuid4().hex,
                )
            task_dir = self.tasks_dir / task_id
            if existing is None:
                staging = self.tasks_dir / f"{STAGING_PREFIX}{uuid.uuid4().hex}"
                (staging / "demos").mkdir(parents=True)
                _write_json_atomic(staging / "task.json", _task_json(info))
                os.rename(staging, task_dir)
                _fsync_dir(self.tasks_dir)
                buffer = self._build(info, ())
            else:
                _write_json_atomic(task_dir / "task.json", _task_json(info))
                buffer = replace(existing, info=info)
            self._buffers[task_id] = buffer
            return buffer

    def delete_task(self, task_id: str) -> None:
        with self._lock(task_id), _as_unavailable(f"deleting task {task_id!r}"):
            self._raise_high_water(self.get(task_id).info.next_demo)
            trash = self.tasks_dir / f"{TRASH_PREFIX}{task_id}-{uuid.uuid4().hex}"
            os.rename(self.tasks_dir / task_id, trash)
            _fsync_dir(self.tasks_dir)
            del self._buffers[task_id]
        shutil.rmtree(trash, ignore_errors=True)

    def find_upload(
        self, task_id: str, idempotency_key: str, body_digest: str
    ) -> StoredDemo | None:
        """The demo an earlier upload with this key stored, if any (a retry gets it back)."""
        return _replay(self.get(task_id), idempotency_key, body_digest)

    def add_demo(
        self,
        task_id: str,
        demo: Demo,
        *,
        incarnation: str | None = None,
        idempotency_key: str | None = None,
        body_digest: str = "",
    ) -> StoredDemo:
        """Embed, store and index one demo; visible to queries only once all of it is stored.

        ``incarnation``: the task's when the upload started (default: now); if the task was
        deleted, or deleted and created again, since then, nothing is stored (TaskNotFound).
        ``idempotency_key``: an upload that already stored a demo under this key returns
        that demo instead of storing a second one."""
        buffer = self.get(task_id)
        incarnation = incarnation or buffer.info.incarnation
        _check_incarnation(buffer, incarnation)
        if idempotency_key and (found := _replay(buffer, idempotency_key, body_digest)):
            return found
        task_dir = self.tasks_dir / task_id
        staging = task_dir / f"{STAGING_PREFIX}{uuid.uuid4().hex}"
        try:
            with _as_unavailable(f"storing a demo in task {task_id!r}"):
                stored = self._stage(staging, demo, task_id, idempotency_key, body_digest)
                with self._lock(task_id):
                    stored = self._commit(task_id, incarnation, staging, stored)
        except FileNotFoundError as exc:
            current = self._buffers.get(task_id)
            if current is None or current.info.incarnation != incarnation:
                raise TaskNotFound(f"task {task_id!r} was deleted during the upload") from exc
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # gone already once committed
        log.info("task %s: stored %s (%d steps)", task_id, stored.demo_id, demo.length)
        return stored

    def _stage(
        self, staging: Path, demo: Demo, task_id: str, key: str | None, digest: str
    ) -> StoredDemo:
        """Everything slow, outside the task's lock: resize, embed, write and fsync.

        The three slow parts (the policy's features of the full-size frames, the retrieval
        embedding of the resized retrieval camera, compressing the resized frames) need
        nothing from each other, and each releases the GIL (torch, ONNX Runtime, zlib), so
        they run side by side; leaving the pool waits for all three, so nothing still writes
        into ``staging`` when a failure removes it."""
        size = self.encoder.image_size
        staging.mkdir()
        with ThreadPoolExecutor(max_workers=3, thread_name_prefix="ricl-stage") as pool:
            policy_job = pool.submit(
                self._policy_features, [demo.images(c) for c in CAMERAS], demo.actions
            )
            cameras = retrieval_cameras(self.encoder)
            embedded = {c: resize_batch_with_pad(demo.images(c), size) for c in cameras}
            features_job = pool.submit(self._embed, embedded, f"{task_id} (new demo)")
            images = embedded | {
                c: resize_batch_with_pad(demo.images(c), size) for c in CAMERAS if c not in cameras
            }
            images_job = pool.submit(_write_demo_arrays, staging / "demo.npz", images, demo)
            features, policy = features_job.result(), policy_job.result()
            images_job.result()
        created = time.time()
        upload = {"idempotency_key": key, "body_digest": digest} if key else {}
        self._write_features(staging, demo, features, policy, {"created_at": created, **upload})
        return StoredDemo("", created, demo.state, demo.actions, features, policy, key, digest)

    def _commit(
        self, task_id: str, incarnation: str, staging: Path, stored: StoredDemo
    ) -> StoredDemo:
        """Under the task's lock: name the staged demo and rename it into place."""
        buffer = self.get(task_id)  # the task may have been deleted meanwhile
        _check_incarnation(buffer, incarnation)
        if stored.idempotency_key and (
            found := _replay(buffer, stored.idempotency_key, stored.body_digest)
        ):
            return found  # a concurrent retry of the same upload won
        stored = replace(stored, demo_id=numbered_demo_id(buffer.info.next_demo))
        info = replace(buffer.info, next_demo=buffer.info.next_demo + 1)
        task_dir = self.tasks_dir / task_id
        # The counter first: if this write fails, nothing was committed.
        _write_json_atomic(task_dir / "task.json", _task_json(info))
        self._buffers[task_id] = replace(buffer, info=info)
        final = task_dir / "demos" / stored.demo_id
        os.rename(staging, final)
        try:
            _fsync_dir(final.parent)
            demos = (*buffer.demos, stored)
            self._buffers[task_id] = self._build(info, demos, buffer)
        except BaseException:  # the client hears of a failure: the demo must not stay stored
            _discard(final)
            raise
        return stored

    def delete_demo(self, task_id: str, demo_id: str) -> None:
        with self._lock(task_id), _as_unavailable(f"deleting {demo_id!r} of task {task_id!r}"):
            buffer = self.get(task_id)
            remaining = tuple(d for d in buffer.demos if d.demo_id != demo_id)
            if len(remaining) == len(buffer.demos):
                raise DemoNotFound(f"task {task_id!r} has no demo {demo_id!r}")
            demos_dir = self.tasks_dir / task_id / "demos"
            trash = demos_dir / f"{TRASH_PREFIX}{demo_id}-{uuid.uuid4().hex}"
            os.rename(demos_dir / demo_id, trash)
            _fsync_dir(demos_dir)
            self._buffers[task_id] = self._build(buffer.info, remaining, buffer)
        shutil.rmtree(trash, ignore_errors=True)

    # ---- helpers -------------------------------------------------------------------------

    def _build(
        self, info: TaskInfo, demos: tuple[StoredDemo, ...], previous: TaskBuffer | None = None
    ) -> TaskBuffer:
        return _build_buffer(info, demos, self.horizon, previous, self.index_finished)

    def _embed(self, images: dict[str, np.ndarray], label: str) -> np.ndarray:
        """(T, tokens, dim) float16 retrieval features of the retrieval cameras' resized
        frames, batched, logged."""
        last_log = time.monotonic()

        def logged(done: int, steps: int) -> None:
            nonlocal last_log
            if time.monotonic() - last_log > 2.0 or done == steps:
                log.info("embedding %s: %d/%d images", label, done, steps)
                last_log = time.monotonic()

        return embed_in_batches(self.encoder, images, self.encode_batch, logged)

    def _policy_features(self, images: list[np.ndarray], actions: np.ndarray) -> np.ndarray | None:
        if self.policy_encoder is None:
            return None
        return np.asarray(self.policy_encoder.encode_steps(images, actions), dtype=np.float16)

    def _write_features(
        self,
        staging: Path,
        demo: Demo,
        features: np.ndarray,
        policy: np.ndarray | None,
        extra_meta: dict,
    ) -> None:
        _save_npy(staging / "features.npy", features)
        meta = {"steps": demo.length, "encoder_id": self.encoder.encoder_id, **extra_meta}
        if policy is not None:
            assert self.policy_encoder is not None
            _save_npy(staging / "policy_features.npy", policy)
            meta["policy_encoder_id"] = self.policy_encoder.encoder_id
        _write_file(staging / "meta.json", json.dumps(meta).encode())
        _fsync_dir(staging)


def _quarantine(path: Path, reason: str) -> None:
    """Move a damaged task or demo out of the way (kept for inspection), so start-up goes on
    and its id can be used again without renaming onto a non-empty directory."""
    target = path.with_name(f"{CORRUPT_PREFIX}{path.name}-{uuid.uuid4().hex[:8]}")
    log.error("%s: %s; moved to %s and not loaded", path, reason, target.name)
    os.rename(path, target)


def _discard(path: Path) -> None:
    trash = path.with_name(f"{TRASH_PREFIX}{path.name}-{uuid.uuid4().hex}")
    os.rename(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


@contextmanager
def _as_unavailable(doing: str) -> Iterator[None]:
    """Resource errors (EMFILE, ENOSPC, ENOMEM...) as StoreUnavailable; others unchanged."""
    try:
        yield
    except (OSError, MemoryError) as exc:
        if is_resource_error(exc):
            raise _unavailable(exc, doing) from exc
        raise


def _check_incarnation(buffer: TaskBuffer, incarnation: str) -> None:
    if buffer.info.incarnation != incarnation:
        raise TaskNotFound(
            f"task {buffer.info.task_id!r} was deleted and created again during the upload; "
            "nothing was stored: upload the demo again"
        )


def _replay(buffer: TaskBuffer, key: str, digest: str) -> StoredDemo | None:
    found = buffer.find_upload(key)
    if found is not None and found.body_digest != digest:
        raise IdempotencyConflict(
            f"Idempotency-Key {key!r} was used for a different upload ({found.demo_id}); "
            "use a new key for every demo and the same key only to retry the same body"
        )
    return found


def _demo_number(demo_id: str) -> int:
    match = DEMO_ID_RE.fullmatch(demo_id)
    return int(match.group(1)) if match else 0


def _task_json(info: TaskInfo) -> dict:
    return {
        "task_id": info.task_id,
        "prompt": info.prompt,
        "description": info.description,
        "created_at": info.created_at,
        "next_demo": info.next_demo,
        "incarnation": info.incarnation,
    }


def _normalise_prompt(prompt: str) -> str:
    return " ".join(prompt.lower().strip().rstrip(".").split())
