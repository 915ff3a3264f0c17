"""Training data: demo folders -> cached small images, retrieval embeddings, neighbours.

Layout read (written by ``python -m sim_client.collect``)::

    DIR/<task_id>/task.json      {"task_id", "prompt", "description"}
    DIR/<task_id>/demo_*.npz     observation/{top,side,wrist}_image (T,H,W,3) uint8,
                                 observation/state (T,8), actions (T,8)

Per demo file two things are computed once and cached under
``<cache>/<sha256 of the file>/``:

* ``images-S.npy``: the three cameras resized with padding to the front end's side S,
  (T, 3, S, S, 3) uint8, memory-mapped when training;
* ``retrieval-<encoder id>.npy``: the frozen encoder's embedding of its camera (the top
  one unless its spec names another), (T, E) float16, exactly as the server's store
  computes it.

Each step of each demo is a query; its neighbours are the nearest steps (L2 over the
retrieval embeddings) of the *other* demos of the same task, as RICL. A task with
more demos than a deployed buffer holds is split into pools of ``pool_size`` demos
(seeded) and neighbours come from the query's pool, so training-time neighbours are
as near as those of a 20-demo upload, not nearer.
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

from client import schema
from client.demos import aux_labels_path
from model.vision import prepare_images
from retrieval_store.demo import action_chunk, unfinished_steps, validate_demo
from retrieval_store.encoder import (
    ImageEncoder,
    embed_in_batches,
    retrieval_embedding,
    retrieval_frames,
)
from retrieval_store.images import resize_batch_with_pad

IMAGE_KEYS = schema.IMAGE_KEYS
STATE_KEY = schema.STATE
ACTIONS_KEY = schema.ACTIONS
# Training demos are recorded locally, not uploaded: longer than the upload limit is fine.
TRAINING_MAX_STEPS = 10_000
ENCODE_BATCH = 32


@dataclass
class DemoRecord:
    task_id: str
    prompt: str
    path: Path
    images: np.ndarray  # (T, 3, S, S, 3) uint8, the front end's input (memory-mapped)
    retrieval: np.ndarray | None  # (T, E) float16, frozen retrieval-camera embedding
    state: np.ndarray  # (T, 8) float32, raw
    actions: np.ndarray  # (T, 8) float32, raw
    aux: np.ndarray | None = None  # (T, aux_dim) privileged targets (client.demos.aux_labels_path)
    digest: str = ""  # of the demo file (file_digest): names its cache folder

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


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _save_atomic(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(f".tmp{os.getpid()}.npy")
    np.save(temporary, array, allow_pickle=False)
    os.replace(temporary, path)


def encode_retrieval(frames: dict[str, np.ndarray], encoder: ImageEncoder) -> np.ndarray:
    """(T, H, W, 3) frames of each retrieval camera -> (T, E) float16 retrieval embeddings
    (as the store computes them)."""
    resized = {c: resize_batch_with_pad(f, encoder.image_size) for c, f in frames.items()}
    return retrieval_embedding(embed_in_batches(encoder, resized, ENCODE_BATCH)).astype(np.float16)


def load_demo(
    path: Path,
    task_id: str,
    prompt: str,
    encoder: ImageEncoder | None,
    image_size: int,
    cache_dir: Path,
) -> DemoRecord:
    """One demo with its cached small images and, unless ``encoder`` is None (the base VLA
    retrieves nothing), its retrieval embeddings."""
    digest = file_digest(path)
    folder = cache_dir / digest
    images_file = folder / f"images-{image_size}.npy"
    retrieval_file = folder / f"retrieval-{_safe(encoder.encoder_id)}.npy" if encoder else None
    missing = not images_file.is_file() or (retrieval_file and not retrieval_file.is_file())
    with np.load(path, allow_pickle=False) as npz:
        state, actions = npz[STATE_KEY], npz[ACTIONS_KEY]
        if missing:
            frames = [npz[key] for key in IMAGE_KEYS]
            validate_demo(*frames, state, actions, max_length=TRAINING_MAX_STEPS)
            if not images_file.is_file():
                _save_atomic(images_file, prepare_images(frames, image_size))
            if retrieval_file and not retrieval_file.is_file():
                assert encoder is not None
                embedded = retrieval_frames(encoder, frames)  # the top's, unless it names others
                _save_atomic(retrieval_file, encode_retrieval(embedded, encoder))
    images = np.load(images_file, mmap_mode="r", allow_pickle=False)
    retrieval = np.load(retrieval_file, allow_pickle=False) if retrieval_file else None
    if len(images) != len(actions) or (retrieval is not None and len(retrieval) != len(actions)):
        raise ValueError(
            f"cached {folder} does not have the {len(actions)} steps of the demo {path}; "
            "delete the cache folder"
        )
    aux_file = aux_labels_path(path)
    aux = np.load(aux_file, allow_pickle=False) if aux_file.is_file() else None
    if aux is not None and len(aux) != len(actions):
        raise ValueError(f"{aux_file} has {len(aux)} steps, the demo {len(actions)}")
    return DemoRecord(
        task_id,
        prompt,
        path,
        images,
        retrieval,
        np.asarray(state, np.float32),
        np.asarray(actions, np.float32),
        aux,
        digest,
    )


def _demo_jobs(demos_dirs: list[Path]) -> list[tuple[Path, str, str]]:
    jobs = []
    for demos_dir in demos_dirs:
        for task_dir in task_dirs(demos_dir):
            task_id, prompt, paths = read_task(task_dir)
            jobs += [(path, task_id, prompt) for path in paths]
    return jobs


def load_demos(
    demos_dirs: str | Path | list[Path],
    encoder: ImageEncoder | None,
    image_size: int,
    cache_dir: str | Path,
    shard: tuple[int, int] = (0, 1),
) -> list[DemoRecord]:
    """Every demo of every task under the folders given; tasks of the same id in several
    folders are one task. ``shard=(i, n)`` keeps every n-th demo starting at i, so n
    processes can fill the cache side by side (``model.train features --shard i/n``)."""
    folders = [Path(p) for p in (demos_dirs if isinstance(demos_dirs, list) else [demos_dirs])]
    index, count = shard
    jobs = _demo_jobs(folders)[index::count]
    return [
        load_demo(path, task_id, prompt, encoder, image_size, Path(cache_dir))
        for path, task_id, prompt in tqdm(jobs, desc="demos", unit="demo")
    ]


def step_chunks(demos: list[DemoRecord], horizon: int) -> list[np.ndarray]:
    """Per demo, (T, horizon, 8) raw action chunks from every step, padded as RICL pads them."""
    return [np.stack([action_chunk(d.actions, t, horizon) for t in range(d.length)]) for d in demos]


def _retrieval(demo: DemoRecord) -> np.ndarray:
    if demo.retrieval is None:
        raise ValueError(f"{demo.path} was loaded without a retrieval encoder")
    return demo.retrieval.astype(np.float32)


def _pools(members: list[int], pool_size: int | None, seed: int) -> list[list[int]]:
    if pool_size is None or len(members) <= pool_size:
        return [members]
    order = np.random.default_rng(seed).permutation(members).tolist()
    count = -(-len(order) // pool_size)
    return [sorted(order[i::count]) for i in range(count)]


class PoolRows:
    """One retrieval pool's embeddings as a matrix, for exact k-NN of each demo's steps among
    the other demos' (what StepIndex.search with exclude_demo gives, but batched: a demo's
    queries against the whole pool are one matrix product, where per-query re-ranking over
    StepIndex's candidates took ~8 min per pass over v3m's 60,750 steps)."""

    CANDIDATES = 8  # extra rows picked by the expanded-form distance, then ranked exactly

    def __init__(self, embeddings: list[np.ndarray], indexed: list[int] | None = None) -> None:
        """``indexed``: per demo, how many of its leading steps may be picked (all of them
        when None); every step is still a query."""
        self.matrix = np.concatenate(embeddings).astype(np.float32)
        self.owner = np.repeat(np.arange(len(embeddings)), [len(e) for e in embeddings])
        self.step = np.concatenate([np.arange(len(e)) for e in embeddings])
        self.squared = np.einsum("ij,ij->i", self.matrix, self.matrix)
        limit = np.asarray(indexed if indexed is not None else [len(e) for e in embeddings])
        self.pickable = self.step < limit[self.owner]

    def nearest_outside(self, demo: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(T, k) pool rows nearest to each step of ``demo`` among the other demos' rows,
        nearest first, and their L2 distances; a pool with fewer than k other rows repeats
        its last."""
        mine = self.owner == demo
        queries = self.matrix[mine]
        approx = self.squared[None, :] - 2.0 * queries @ self.matrix.T + self.squared[mine][:, None]
        approx[:, mine | ~self.pickable] = np.inf  # never its own steps, nor unindexed ones
        m = min(k + self.CANDIDATES, int((~mine & self.pickable).sum()))  # all pickable
        rows = np.argpartition(approx, m - 1, axis=1)[:, :m]  # (T, m)
        diff = self.matrix[rows] - queries[:, None, :]
        exact = np.sqrt(np.einsum("tme,tme->tm", diff, diff))
        order = np.lexsort((rows, exact))[:, :k]  # by distance, then row: deterministic
        near = np.take_along_axis(rows, order, axis=1)
        dist = np.take_along_axis(exact, order, axis=1)
        if near.shape[1] < k:  # tiny tasks: repeat the last
            pad = k - near.shape[1]
            near = np.concatenate([near, np.repeat(near[:, -1:], pad, axis=1)], axis=1)
            dist = np.concatenate([dist, np.repeat(dist[:, -1:], pad, axis=1)], axis=1)
        return near, dist


def training_neighbours(
    demos: list[DemoRecord],
    k: int,
    pool_size: int | None = None,
    seed: int = 0,
    index_finished: bool = True,
) -> Neighbours:
    """Each step's k nearest steps among the other demos of its task's pool (nearest first);
    without ``index_finished``, among their unfinished steps only, as a server with
    RICL_INDEX_FINISHED_STEPS=false retrieves (retrieval_store.demo.unfinished_steps)."""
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
        for pool in _pools(members, pool_size, seed):
            indexed = None if index_finished else [unfinished_steps(demos[i].actions) for i in pool]
            pool_rows = PoolRows([_retrieval(demos[i]) for i in pool], indexed)
            for local, i in enumerate(pool):
                near, dist = pool_rows.nearest_outside(local, k)
                rows = slice(offsets[i], offsets[i] + demos[i].length)
                demo_idx[rows] = np.asarray(pool)[pool_rows.owner[near]]
                step_idx[rows] = pool_rows.step[near]
                distance[rows] = dist
    return Neighbours(demo_idx, step_idx, distance)
