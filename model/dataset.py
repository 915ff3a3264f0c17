"""Every step of every demo as a training query, with its retrieved groups, in batches.

Rows are global step ids (demos in order). Everything a batch needs that does not
change during training is precomputed once: normalised states and chunks, FAST
tokens, and (for the interpolation layer) each step's copy table. The neighbours'
camera features come from ``features``, a cache of the front end's output over every
step that the trainer refreshes (``refresh_features``): a neighbour is encoded by the
current network without a gradient, the query with one.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from client.schema import GRIPPER_INDEX
from model import cue
from model.batch import Batch, hide_joints, pad_tokens
from model.data import DemoRecord, Neighbours, step_chunks
from model.decoding import copy_table
from model.fast import FastTokenizer
from model.model import Context, RiclConfig, RiclTransformer
from model.normalize import NormStats
from model.vision import random_shift

FEATURE_BATCH = 256
FEATURE_SAVE_S = 60.0  # a resumable feature pass records its progress this often
HAND_COLUMNS = 4  # aux labels after the slots: TCP x, y, z and the hand's yaw (sim_client)


@dataclass
class Augment:
    """Training-time perturbations of a context (chances are per context).

    ``wrong_prompt``: every group gets another task's prompt, while the neighbours still
    show this task: the network learns to read the task from its context when the prompt
    is no help, as with a new task's unfamiliar prompt. ``unrelated_neighbours``: the
    neighbours come from other tasks while the prompt is right: it learns to fall back on
    the prompt when retrieval returns nothing relevant (the paper's "no loss" check).
    ``cue_dropout``: the neighbours' object cues read absent (model.cue), as for demos that
    grasp nothing (a push): every priming demo grasps, so without it a head that reads the
    cue has never seen one missing.
    """

    shift: bool = True  # random shifts of the query's images
    wrong_prompt: float = 0.0
    unrelated_neighbours: float = 0.0
    state_dropout: float = 0.0  # chance per context that the query's joint positions are hidden
    cue_dropout: float = 0.0


class TrainingSet:
    def __init__(
        self,
        demos: list[DemoRecord],
        neighbours: Neighbours | None,
        config: RiclConfig,
        norm: NormStats,
        tokenizer: FastTokenizer,
        prompt_inputs: dict[str, np.ndarray],
        copies: bool = True,
    ) -> None:
        """``copies``: precompute copy tables for the token interpolation layer (RICL only)."""
        k = config.num_neighbours
        if k and neighbours is None:
            raise ValueError(f"{k} neighbours per query requested but none were computed")
        self.demos = demos
        self.config = config
        self.tokenizer = tokenizer
        lengths = [d.length for d in demos]
        self.offsets = np.cumsum([0, *lengths])
        self.demo_of_row = np.repeat(np.arange(len(demos)), lengths)
        self.step_of_row = np.concatenate([np.arange(n) for n in lengths])
        self.states = norm.state.normalize(np.concatenate([d.state for d in demos]))
        chunks = np.concatenate(step_chunks(demos, tokenizer.horizon))
        self.chunks = norm.actions.normalize(chunks)
        self.tokens = [tokenizer.encode(c) for c in tqdm(self.chunks, desc="FAST", unit="chunk")]
        prompt_of_demo = np.stack([prompt_inputs[d.prompt] for d in demos])
        self.prompts = prompt_of_demo[self.demo_of_row]
        self.neighbour_rows = (
            self.offsets[neighbours.demo] + neighbours.step if neighbours is not None else None
        )
        self.distance = neighbours.distance[:, 0] if neighbours is not None else None
        width = config.aux_dim + 3 * config.aux_slots + HAND_COLUMNS
        self.aux, self.has_aux = _aux_targets(demos, width)
        self.copy_tables = self._copy_tables() if (k and copies) else None
        self.features: np.ndarray | None = None  # (N, cameras, feature_dim) float16
        # a frozen front end's query features, (N, views, cameras, feature_dim) float16:
        # view 0 of the images as they are, the others randomly shifted (cache_query_features)
        self.query_features: np.ndarray | None = None
        prompt_of_task = {d.task_id: d.prompt for d in demos}
        tasks = sorted(prompt_of_task)
        task_of_demo = np.array([tasks.index(d.task_id) for d in demos])
        self.task_of_row = task_of_demo[self.demo_of_row]
        self.prompt_of_task = np.stack([prompt_inputs[prompt_of_task[t]] for t in tasks])
        # (N, cameras, cue.STEP_WIDTH): each step's grasp colour and own object cue
        self.step_cues = self._step_cues() if (k and config.object_cue) else None
        # (N, K, cue.INPUT_WIDTH): each row's cue inputs against its own retrieved neighbours,
        # searched once: the colour search costs ~10x the head's step, and those neighbours
        # are the same every epoch (only unrelated-neighbour augmentation departs from them)
        self.retrieved_cues = self._retrieved_cues() if self.step_cues is not None else None

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def token_lengths(self) -> np.ndarray:
        return np.array([len(t) for t in self.tokens])

    def _copy_tables(self) -> np.ndarray:
        """Per step that is some query's nearest neighbour: the copy table the layer offers
        (model.decoding); -1 rows for steps that never are."""
        assert self.neighbour_rows is not None
        total = self.tokenizer.horizon * self.tokenizer.dim
        tables = np.full((len(self), total + 1), -1, dtype=np.int32)
        eos = self.config.eos_id
        nearest = np.unique(self.neighbour_rows[:, 0])
        for row in tqdm(nearest, desc="copy tables", unit="chunk"):
            tables[row] = copy_table(self.tokenizer, self.tokens[row], eos)
        return tables

    def _step_cues(self) -> np.ndarray:
        demos = tqdm(self.demos, desc="object cues", unit="demo")
        return np.concatenate(
            [cue.step_cues(np.asarray(d.images), d.actions[:, GRIPPER_INDEX]) for d in demos]
        )

    def _retrieved_cues(self, batch: int = 64) -> np.ndarray:
        assert self.step_cues is not None and self.neighbour_rows is not None
        starts = tqdm(range(0, len(self), batch), desc="cue inputs", unit="batch")
        return np.concatenate(
            [self._search_cues(np.arange(s, min(s + batch, len(self)))) for s in starts]
        )

    def _search_cues(self, rows: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        assert self.step_cues is not None and self.neighbour_rows is not None
        near = self.neighbour_rows[rows] if near is None else near
        return cue.cue_inputs(self.images(rows), self.step_cues[near])

    def _cues(self, rows: np.ndarray, near: np.ndarray) -> torch.Tensor | None:
        """(B, K, cue.INPUT_WIDTH) object cue inputs of ``rows`` against neighbours ``near``:
        the precomputed ones where ``near`` is the row's own retrieval, searched otherwise."""
        if self.step_cues is None:
            return None
        assert self.retrieved_cues is not None and self.neighbour_rows is not None
        cues = self.retrieved_cues[rows].copy()
        changed = (near != self.neighbour_rows[rows]).any(1)
        if changed.any():
            cues[changed] = self._search_cues(rows[changed], near[changed])
        return torch.from_numpy(cues)

    def _grasp_colours(self, near: np.ndarray) -> torch.Tensor | None:
        """(B, K, 3) the grasp colours of neighbours ``near`` (NaN: none), for a context gate."""
        if self.step_cues is None:
            return None
        return torch.from_numpy(cue.stored_grasp_colours(self.step_cues[near]))

    def images(self, rows: np.ndarray) -> np.ndarray:
        return np.stack([self.demos[self.demo_of_row[r]].images[self.step_of_row[r]] for r in rows])

    def refresh_features(self, model: RiclTransformer, progress: bool = True) -> None:
        """Encode every step with the model's current front end (neighbours read these)."""
        if not self.config.num_neighbours:
            return
        unshifted = torch.Generator()  # one view: never shifts
        encoded = self._encode_steps(model, 1, unshifted, "neighbour features", progress, True)
        self.features = encoded[:, 0]

    def cache_query_features(
        self,
        model: RiclTransformer,
        views: int,
        seed: int,
        progress: bool = True,
        cache_dir: str | Path | None = None,
    ) -> None:
        """Encode every step's images ``views`` times with the model's (frozen) front end,
        view 0 unshifted and the others randomly shifted, so that batches carry features
        instead of pixels: a step then costs the transformer alone.

        With ``cache_dir`` the result is kept there under a key of everything it depends
        on (the front end's weights, the demo files in order, views, seed), so a resumed
        run, or another network trained on the same frozen front end, reads it back
        instead of spending most of an hour on it again."""
        path = None
        if cache_dir is not None:
            key = self._query_feature_key(model, views, seed)
            path = Path(cache_dir) / "query-features" / f"{key}.npy"
            if path.is_file():
                cached = np.load(path, allow_pickle=False)
                if cached.shape == self._query_feature_shape(views):
                    self.query_features = cached
                    return
        generator = torch.Generator().manual_seed(seed)
        if path is None:
            self.query_features = self._encode_steps(
                model, views, generator, "query features", progress
            )
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.with_suffix(".lock"), "w") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:  # another run is filling this entry: do not share its file
                self.query_features = self._encode_steps(
                    model, views, generator, "query features", progress
                )
                return
            self._encode_steps(model, views, generator, "query features", progress, partial=path)
            os.replace(_partial_paths(path)[0], path)  # complete: what the next run reads
            _partial_paths(path)[1].unlink(missing_ok=True)
        self.query_features = np.load(path, allow_pickle=False)

    def _query_feature_shape(self, views: int) -> tuple[int, ...]:
        return (len(self), views, self.config.cameras, self.config.feature_dim)

    def _query_feature_key(self, model: RiclTransformer, views: int, seed: int) -> str:
        key = hashlib.sha256(f"views={views} seed={seed} size={self.config.image_size}".encode())
        for name, tensor in sorted(model.front_end.state_dict().items()):
            key.update(name.encode())
            key.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        for demo in self.demos:
            key.update((demo.digest or str(demo.path)).encode())
        return key.hexdigest()[:32]

    @torch.no_grad()
    def _encode_steps(
        self,
        model: RiclTransformer,
        views: int,
        generator: torch.Generator,
        desc: str,
        progress: bool,
        bf16: bool = False,
        partial: Path | None = None,
    ) -> np.ndarray:
        """(N, views, cameras, feature_dim) float16: every step's images through the front end
        in eval mode, view 0 as they are and the others randomly shifted by ``generator``.

        With ``partial`` (the finished array's path) the rows are written into a file beside
        it and, every FEATURE_SAVE_S, how far it got with the generator's state, so an
        interrupted pass goes on where it stopped and gives the uninterrupted one's array."""
        was_training = model.training
        model.eval()
        shape = (len(self), views, self.config.cameras, self.config.feature_dim)
        out, begin = _feature_array(shape, partial, generator)
        saved = time.monotonic()
        bar = tqdm(range(0, len(self), FEATURE_BATCH), desc=desc, disable=not progress,
                   initial=begin // FEATURE_BATCH)  # fmt: skip
        for start in range(begin, len(self), FEATURE_BATCH):
            if partial is not None and time.monotonic() - saved > FEATURE_SAVE_S:
                _save_progress(out, start, generator, partial)
                saved = time.monotonic()
            rows = np.arange(start, min(start + FEATURE_BATCH, len(self)))
            images = torch.from_numpy(self.images(rows))
            for view in range(views):
                shown = random_shift(images, generator) if view else images
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    out[rows, view] = model.encode_images(shown).float().numpy()
            bar.update()
        bar.close()
        model.train(was_training)
        if isinstance(out, np.memmap):
            out.flush()
        return out

    def _query_inputs(
        self, rows: np.ndarray, generator: torch.Generator, shift: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The query's images, or (with cached features) an empty image tensor and one
        view's features per row: a random view when shifting, else the unshifted one."""
        if self.query_features is None:
            images = torch.from_numpy(self.images(rows))
            return (random_shift(images, generator) if shift else images), None
        views = self.query_features.shape[1]
        view = torch.randint(0, views, (len(rows),), generator=generator).numpy() if shift else 0
        features = torch.from_numpy(self.query_features[rows, view].astype(np.float32))
        return torch.zeros(len(rows), 0, dtype=torch.uint8), features

    def _aligned_copies(self, nearest: int, query: list[int]) -> list[int]:
        assert self.copy_tables is not None
        table = self.copy_tables[nearest]
        lengths = self.tokenizer.token_lengths()
        offsets = np.concatenate([[0], np.cumsum(lengths[np.asarray(query, dtype=np.int64)])])
        return table[np.minimum(offsets, len(table) - 1)].tolist()

    def _draw(self, count: int, chance: float, generator: torch.Generator) -> np.ndarray:
        return (torch.rand(count, generator=generator) < chance).numpy()

    def _wrong_prompts(
        self, rows: np.ndarray, prompts: torch.Tensor, chance: float, generator: torch.Generator
    ) -> None:
        tasks = len(self.prompt_of_task)
        for i in np.flatnonzero(self._draw(len(rows), chance, generator)):
            shift = int(torch.randint(1, max(tasks, 2), (1,), generator=generator))
            other = (self.task_of_row[rows[i]] + shift) % tasks
            prompts[i] = torch.from_numpy(self.prompt_of_task[other])

    def _unrelated(
        self,
        rows: np.ndarray,
        near: np.ndarray,
        distance: np.ndarray,
        chance: float,
        generator: torch.Generator,
    ) -> None:
        """Swap the neighbours of some queries for steps of other tasks, nearest first."""
        if chance <= 0:
            return
        assert self.neighbour_rows is not None
        # steps that have a copy table (every training query's nearest has one)
        pool = np.unique(self.neighbour_rows[:, 0])
        for i in np.flatnonzero(self._draw(len(rows), chance, generator)):
            others = pool[self.task_of_row[pool] != self.task_of_row[rows[i]]]
            picks = torch.randint(0, len(others), (near.shape[1],), generator=generator)
            chosen = others[picks.numpy()]
            query = self._retrieval(rows[i])
            gaps = np.array([np.linalg.norm(self._retrieval(r) - query) for r in chosen])
            order = np.argsort(gaps)
            near[i], distance[i] = chosen[order], gaps[order[0]]

    def _retrieval(self, row: int) -> np.ndarray:
        demo = self.demos[self.demo_of_row[row]]
        assert demo.retrieval is not None
        return demo.retrieval[self.step_of_row[row]].astype(np.float32)

    def batch(
        self,
        rows: np.ndarray,
        generator: torch.Generator,
        augment: Augment,
        tokens: bool = True,
        near: np.ndarray | None = None,
    ) -> Batch:
        """The contexts of ``rows``; ``tokens`` False: just BOS for the query (chunk head only);
        ``near``: (B, K) rows to use as the neighbours, nearest first, instead of each row's
        own retrieval."""
        cfg, k = self.config, self.config.num_neighbours
        rows = np.asarray(rows)
        images, query_features = self._query_inputs(rows, generator, augment.shift)
        if k:
            if self.features is None:
                raise RuntimeError("call refresh_features(model) before asking for batches")
            assert self.neighbour_rows is not None and self.distance is not None
            if near is None:
                near = self.neighbour_rows[rows].copy()  # (B, k)
                distance = self.distance[rows].copy()
            else:
                nearest = np.stack([self._retrieval(int(r)) for r in near[:, 0]])
                queries = np.stack([self._retrieval(int(r)) for r in rows])
                distance = np.linalg.norm(nearest - queries, axis=1).astype(np.float32)
            self._unrelated(rows, near, distance, augment.unrelated_neighbours, generator)
            features = torch.from_numpy(self.features[near])
            cues = self._cues(rows, near)
            colours = self._grasp_colours(near)
            if cues is not None and augment.cue_dropout > 0:
                dropped = torch.rand(len(rows), generator=generator) < augment.cue_dropout
                cues[dropped] = 0.0
                if colours is not None:
                    colours[dropped] = float("nan")  # read absent, as the cue
            groups = np.concatenate([near, rows[:, None]], axis=1)
            neighbour_chunks = torch.from_numpy(self.chunks[near])
            distance = torch.from_numpy(distance)
        else:
            features = torch.zeros(len(rows), 0, cfg.cameras, cfg.feature_dim)
            cues = colours = None
            groups = rows[:, None]
            neighbour_chunks = torch.zeros(len(rows), 0, cfg.horizon, cfg.action_dim)
            distance = torch.zeros(len(rows))
        prompts = torch.from_numpy(self.prompts[rows][:, None].repeat(groups.shape[1], 1))
        if augment.wrong_prompt > 0:
            self._wrong_prompts(rows, prompts, augment.wrong_prompt, generator)
        targets_list = (
            [[*t[: cfg.max_action_tokens - 1], cfg.eos_id] for t in (self.tokens[r] for r in rows)]
            if tokens
            else [[] for _ in rows]
        )
        query_len = max(len(t) for t in targets_list) if tokens else 1
        query_actions = pad_tokens(
            [[cfg.bos_id, *t[:-1]] for t in targets_list], query_len, cfg.pad_id
        )
        targets = pad_tokens(targets_list, query_len, cfg.pad_id)
        copies = (
            pad_tokens(
                [
                    self._aligned_copies(int(n), self.tokens[r])
                    for n, r in zip(near[:, 0], rows, strict=True)
                ],
                query_len,
                cfg.eos_id,
            )
            if tokens and k and self.copy_tables is not None
            else torch.full_like(targets, cfg.eos_id)
        )
        states = torch.from_numpy(self.states[groups])
        if augment.state_dropout > 0:
            hide = torch.rand(len(rows), generator=generator) < augment.state_dropout
            states[hide, -1] = hide_joints(states[hide, -1])
        context = Context(
            query_images=images,
            neighbour_features=features,
            prompts=prompts,
            states=states,
            neighbour_chunks=neighbour_chunks,
            query_actions=query_actions,
            query_features=query_features,
            cues=cues,
            grasp_colours=colours,
        )
        return Batch(
            context,
            targets,
            targets == cfg.pad_id,
            copies,
            distance,
            torch.from_numpy(self.chunks[rows]),
            torch.from_numpy(self.aux[rows]),
            torch.from_numpy(self.has_aux[rows]),
        )


def _aux_targets(demos: list[DemoRecord], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, dim) privileged targets where a demo has them, and the mask of those rows.
    Missing values (no labels, an item not in the scene, an older label file) are NaN."""
    rows = []
    for d in demos:
        row = np.full((d.length, dim), np.nan, np.float32)
        if d.aux is not None:
            row[:, : min(dim, d.aux.shape[1])] = d.aux[:, :dim]
        rows.append(row)
    has = [np.full(d.length, d.aux is not None) for d in demos]
    return np.concatenate(rows), np.concatenate(has)


def _partial_paths(path: Path) -> tuple[Path, Path]:
    """An unfinished feature pass: its array, and how far it got (rows, generator state)."""
    return path.with_suffix(".partial.npy"), path.with_suffix(".progress.npz")


def _feature_array(
    shape: tuple[int, ...], partial: Path | None, generator: torch.Generator
) -> tuple[np.ndarray, int]:
    """The array to fill and the first row still to encode: in memory without ``partial``;
    else the file an interrupted pass left (its generator restored), or a new one."""
    if partial is None:
        return np.empty(shape, np.float16), 0
    array_path, progress_path = _partial_paths(partial)
    if array_path.is_file() and progress_path.is_file():
        out = np.lib.format.open_memmap(array_path, mode="r+")
        if out.shape == shape and out.dtype == np.float16:
            with np.load(progress_path, allow_pickle=False) as progress:
                generator.set_state(torch.from_numpy(progress["rng"].copy()))
                return out, int(progress["rows"])
        del out
    progress_path.unlink(missing_ok=True)
    return np.lib.format.open_memmap(array_path, "w+", np.float16, shape), 0


def _save_progress(out: np.ndarray, rows: int, generator: torch.Generator, partial: Path) -> None:
    """Rows [0, rows) are on disk: flush them, then record it in one atomic replace."""
    if isinstance(out, np.memmap):
        out.flush()
    progress_path = _partial_paths(partial)[1]
    tmp = progress_path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez(tmp, rows=np.int64(rows), rng=generator.get_state().numpy())
    os.replace(tmp, progress_path)
