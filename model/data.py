"""Training data: demo folders -> cached image features, tokens, training-time neighbours.

Layout read (written by ``python -m sim_client.collect``)::

    DIR/<task_id>/task.json      {"task_id", "prompt", "description"}
    DIR/<task_id>/demo_*.npz     observation/{top,side,wrist}_image (T,H,W,3) uint8,
                                 observation/state (T,8), actions (T,8)

Image features of the three cameras are computed once per demo file and cached
as ``<cache>/<encoder_id>/<sha256 of the file>.npy`` (float16, (T, 3, tokens, dim)),
so a second run, or ``finetune`` after ``prime``, costs no encoder time.

Each step of each demo is a query; its neighbours are the nearest steps (L2 over
top-camera retrieval embeddings) of the *other* demos of the same task, as RICL.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from retrieval_store.demo import CAMERAS, action_chunk, validate_demo
from retrieval_store.encoder import ImageEncoder, retrieval_embedding
from retrieval_store.images import resize_batch_with_pad
from retrieval_store.index import StepIndex

IMAGE_KEYS = tuple(f"observation/{camera}_image" for camera in CAMERAS)
STATE_KEY = "observation/state"
ACTIONS_KEY = "actions"


@dataclass
class DemoRecord:
    task_id: str
    prompt: str
    path: Path
    features: np.ndarray  # (T, 3, tokens, dim) float16
    state: np.ndarray  # (T, 8) float32, raw
    actions: np.ndarray  # (T, 8) float32, raw

    @property
    def length(self) -> int:
        return len(self.actions)


@dataclass
class Neighbours:
    """For every step (rows in demo order), its k neighbours from other demos of its task."""

    demo: np.ndarray  # (N, k) int: index into the demo list
    step: np.ndarray  # (N, k) int
    distance: np.ndarray  # (N, k) float32, L2, nearest first


def task_dirs(demos_dir: str | Path) -> list[Path]:
    """``DIR`` itself when it holds task.json (one task), else its sub-folders that do."""
    demos_dir = Path(demos_dir)
    if (demos_dir / "task.json").is_file():
        return [demos_dir]
    found = sorted(p for p in demos_dir.iterdir() if (p / "task.json").is_file())
    if not found:
        raise FileNotFoundError(f"no task folders (with task.json) under {demos_dir}")
    return found


def read_task(task_dir: Path) -> tuple[str, str, list[Path]]:
    meta = json.loads((task_dir / "task.json").read_text())
    demos = sorted(task_dir.glob("demo_*.npz"))
    if not demos:
        raise FileNotFoundError(f"{task_dir} has task.json but no demo_*.npz files")
    return str(meta.get("task_id", task_dir.name)), str(meta["prompt"]), demos


def file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:32]


def _cache_path(cache_dir: Path, encoder_id: str, demo_path: Path) -> Path:
    safe_id = re.sub(r"[^A-Za-z0-9._-]+", "_", encoder_id)
    return cache_dir / safe_id / f"{file_digest(demo_path)}.npy"


def encode_demo_images(
    arrays: dict[str, np.ndarray], encoder: ImageEncoder, batch_size: int = 32
) -> np.ndarray:
    """(T, 3, tokens, dim) float16 features of the three cameras, resized with padding."""
    per_camera = []
    for key in IMAGE_KEYS:
        images = arrays[key]
        chunks = [
            encoder.encode(resize_batch_with_pad(images[i : i + batch_size], encoder.image_size))
            for i in range(0, len(images), batch_size)
        ]
        per_camera.append(np.concatenate(chunks))
    return np.stack(per_camera, axis=1).astype(np.float16)


def load_demo(
    path: Path, task_id: str, prompt: str, encoder: ImageEncoder, cache_dir: Path
) -> DemoRecord:
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in (*IMAGE_KEYS, STATE_KEY, ACTIONS_KEY)}
    demo = validate_demo(
        arrays[IMAGE_KEYS[0]],
        arrays[IMAGE_KEYS[1]],
        arrays[IMAGE_KEYS[2]],
        arrays[STATE_KEY],
        arrays[ACTIONS_KEY],
    )
    cached = _cache_path(cache_dir, encoder.encoder_id, path)
    if cached.is_file():
        features = np.load(cached, allow_pickle=False)
    else:
        features = encode_demo_images(arrays, encoder)
        cached.parent.mkdir(parents=True, exist_ok=True)
        temporary = cached.with_suffix(f".tmp{os.getpid()}.npy")
        np.save(temporary, features, allow_pickle=False)
        os.replace(temporary, cached)
    if features.shape[0] != demo.length:
        raise ValueError(
            f"cached features {cached} have {features.shape[0]} steps, the demo "
            f"{path} has {demo.length}; delete the cache file"
        )
    return DemoRecord(task_id, prompt, path, features, demo.state, demo.actions)


def _demo_jobs(demos_dir: str | Path) -> list[tuple[Path, str, str]]:
    jobs = []
    for task_dir in task_dirs(demos_dir):
        task_id, prompt, paths = read_task(task_dir)
        jobs += [(path, task_id, prompt) for path in paths]
    return jobs


def load_demos(
    demos_dir: str | Path,
    encoder: ImageEncoder,
    cache_dir: str | Path,
    shard: tuple[int, int] = (0, 1),
) -> list[DemoRecord]:
    """Every demo of every task under ``demos_dir``, features from the cache or the encoder.

    ``shard=(i, n)`` keeps every n-th demo starting at i, so n processes can fill the
    cache side by side (``python -m model.train features --shard i/n``).
    """
    index, count = shard
    jobs = _demo_jobs(demos_dir)[index::count]
    return [
        load_demo(path, task_id, prompt, encoder, Path(cache_dir))
        for path, task_id, prompt in tqdm(jobs, desc="demo features", unit="demo")
    ]


def step_chunks(demos: list[DemoRecord], horizon: int) -> list[np.ndarray]:
    """Per demo, (T, horizon, 8) raw action chunks from every step, padded as RICL pads them."""
    return [np.stack([action_chunk(d.actions, t, horizon) for t in range(d.length)]) for d in demos]


def training_neighbours(demos: list[DemoRecord], k: int) -> Neighbours:
    """Each step's k nearest steps among the other demos of its task (nearest first)."""
    total = sum(d.length for d in demos)
    demo_idx = np.zeros((total, k), dtype=np.int64)
    step_idx = np.zeros((total, k), dtype=np.int64)
    distance = np.zeros((total, k), dtype=np.float32)
    offsets = np.cumsum([0] + [d.length for d in demos])
    by_task: dict[str, list[int]] = {}
    for i, d in enumerate(demos):
        by_task.setdefault(d.task_id, []).append(i)
    for task_id, members in by_task.items():
        if len(members) < 2:
            raise ValueError(
                f"task {task_id!r} has one demo; training-time retrieval takes "
                "neighbours from the other demos of the same task, so give it >= 2"
            )
        embeddings = [
            retrieval_embedding(demos[i].features[:, 0].astype(np.float32)) for i in members
        ]
        index = StepIndex(embeddings)
        for local, i in enumerate(members):
            hits = index.search(embeddings[local], k, exclude_demo=np.full(demos[i].length, local))
            rows = slice(offsets[i], offsets[i + 1])
            for t, found in enumerate(hits):
                found = found + [found[-1]] * (k - len(found))  # tiny tasks: repeat the last
                demo_idx[rows.start + t] = [members[h.demo] for h in found]
                step_idx[rows.start + t] = [h.step for h in found]
                distance[rows.start + t] = [h.distance for h in found]
    return Neighbours(demo_idx, step_idx, distance)
