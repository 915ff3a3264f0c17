"""Batched prediction from a checkpoint: the pipeline a policy runs, one named step each.

    query frames -> the front end's input size -> normalise state -> prompt inputs (cached)
    -> context with the neighbours' stored features, states and chunks
    -> head "chunk": one pass, the regressed chunk, REGENT's interpolation in action space
       head "tokens": greedy FAST decoding under the length grammar, RICL's interpolation
       layer on the nearest neighbour's aligned tokens, FAST decode
    -> unnormalise actions

Inputs are duck-typed (anything with the attributes below), so the server can pass
its own Query / Neighbour objects without this package importing the server.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from client.schema import GRIPPER_INDEX
from model import cue
from model.batch import hide_joints, pad_tokens
from model.checkpoint import Checkpoint, checkpoint_id, load_checkpoint
from model.decoding import ActionGrammar, copy_table
from model.interpolation import interpolated_chunk, interpolation_weight
from model.model import Context
from model.text import prompt_inputs
from model.vision import prepare_images

log = logging.getLogger(__name__)

HEADS = ("tokens", "chunk")
PROMPT_CACHE_SIZE = 256  # prompts kept embedded (least recently used dropped)
COPY_TABLE_CACHE_SIZE = 4096  # neighbour chunks kept as copy tables (~1.5 ms each to build)
# Speculate only where the draft is mostly kept. At w >= 0.5 the interpolated argmax is the
# copy whatever the network says; with the shipped default, drafts were kept 96 % of the
# time at w ~ 0.28 and 1-2 % at w ~ 0.014 (benchmarks/bench_speculative.py, 6 queries each)
DRAFT_MIN_WEIGHT = 0.25
ENCODE_BATCH = 64


class QueryLike(Protocol):
    images: Sequence[np.ndarray]  # top, side, wrist: (H, W, 3) uint8, any size
    state: np.ndarray  # (8,)
    prompt: str


class NeighbourLike(Protocol):
    distance: float
    actions: np.ndarray  # (horizon, 8) raw chunk from the neighbour's step
    state: np.ndarray  # (8,)
    policy_features: np.ndarray | None  # (cameras, config.stored_feature_dim), from encode_steps
    prompt: str


@dataclass
class Prediction:
    actions: np.ndarray  # (horizon, 8) float32, unnormalised
    head: str  # "tokens" or "chunk"
    tokens: list[int]  # the FAST tokens decoded (EOS excluded); empty for the chunk head
    decode_ok: bool
    decode_problem: str  # empty when decode_ok
    interpolation_weight: float  # w of the nearest neighbour; 0.0 without the layer
    nearest_distance: float | None
    # How far the network's own output is from replaying the nearest neighbour: the share
    # of decoded tokens where its argmax differs from the copy (tokens head), or the mean
    # absolute difference of the normalised chunks (chunk head). None without neighbours.
    differs_from_neighbour: float | None
    # model.gate: the probability that the neighbours show the prompt's task (below
    # model.gate.THRESHOLD the base's chunk was served); None without a context gate
    context_gate: float | None = None


class Predictor:
    def __init__(
        self,
        ckpt: Checkpoint,
        interpolation_lambda: float | None = None,
        head: str | None = None,
        hide_joints: bool | None = None,
        draft: int = 0,
        draft_min_weight: float | None = None,
    ) -> None:
        """``hide_joints``: the query's joint positions are hidden as in state-dropout
        training (model.batch.hide_joints); None: the checkpoint's serve_hide_joints.
        ``draft``: tokens head, speculative decoding with up to this many of the nearest
        neighbour's aligned tokens verified per pass (0: one token per pass), for batches
        whose every interpolation weight is at least ``draft_min_weight`` (None:
        DRAFT_MIN_WEIGHT); the tokens are the same either way (RiclTransformer.generate)."""
        if interpolation_lambda is not None and interpolation_lambda <= 0:
            raise ValueError(f"interpolation_lambda must be positive, got {interpolation_lambda}")
        if draft < 0:
            raise ValueError(f"draft must be >= 0, got {draft}")
        self.draft = draft
        self.draft_min_weight = DRAFT_MIN_WEIGHT if draft_min_weight is None else draft_min_weight
        self.head = head or ckpt.meta.default_head
        if self.head not in HEADS:
            raise ValueError(f"unknown action head {self.head!r}; use one of {HEADS}")
        ckpt.meta.check_head_trained(self.head)
        self.ckpt = ckpt
        self._lambda_override = interpolation_lambda
        self.hide_joints = ckpt.meta.serve_hide_joints if hide_joints is None else hide_joints
        self.config = ckpt.config
        self.model = ckpt.model.eval()
        self._prompt_cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._copy_tables: OrderedDict[bytes, list[int]] = OrderedDict()
        self._copy_tables_lock = threading.Lock()
        self.grammar = ActionGrammar.for_tokenizer(ckpt.tokenizer, ckpt.config)
        weights = checkpoint_id(ckpt.path) if ckpt.path else "unsaved"
        self.encoder_id = f"front-end:{weights}@{self.config.image_size}"

    @classmethod
    def from_checkpoint(cls, path: str | Path, head: str | None = None) -> Predictor:
        return cls(load_checkpoint(path), head=head)

    @property
    def horizon(self) -> int:
        return self.ckpt.meta.horizon

    @property
    def interpolation_lambda(self) -> float:
        """The override, else the checkpoint's serving lambda, else its training lambda."""
        for lam in (self._lambda_override, self.ckpt.meta.serve_lambda):
            if lam is not None:
                return lam
        return self.config.interpolation_lambda

    @property
    def interpolates(self) -> bool:
        return self.config.interpolates

    # --- the store's per-step features ----------------------------------------------

    @torch.inference_mode()
    def encode_steps(self, images: list[np.ndarray], actions: np.ndarray) -> np.ndarray:
        """A demo's per camera (T, H, W, 3) frames and (T, 8) actions -> (T, cameras,
        config.stored_feature_dim) float16 (StepEncoder): the front end's features, then,
        for a network that reads the object cue, the step's cue columns (model.cue)."""
        prepared = prepare_images(images, self.config.image_size)
        out = [
            self.model.encode_images(torch.from_numpy(prepared[i : i + ENCODE_BATCH]))
            for i in range(0, len(prepared), ENCODE_BATCH)
        ]
        features = torch.cat(out).numpy()
        if self.config.object_cue:
            gripper = np.asarray(actions, np.float32)[:, GRIPPER_INDEX]
            if len(gripper) != len(prepared):
                raise ValueError(f"{len(prepared)} frames but {len(gripper)} actions")
            features = np.concatenate([features, cue.step_cues(prepared, gripper)], -1)
        return features.astype(np.float16)

    # --- one batch of queries -----------------------------------------------------------

    def _prompts(self, prompts: list[str]) -> list[np.ndarray]:
        missing = sorted({p for p in prompts if p not in self._prompt_cache})
        if missing:
            values = prompt_inputs(missing, self.config.prompt_encoder, self.ckpt.words)
            self._prompt_cache.update(zip(missing, values, strict=True))
        for p in prompts:
            self._prompt_cache.move_to_end(p)
        while len(self._prompt_cache) > PROMPT_CACHE_SIZE:
            self._prompt_cache.popitem(last=False)
        return [self._prompt_cache[p] for p in prompts]

    def _neighbour_chunk(self, neighbour: NeighbourLike) -> np.ndarray:
        actions = np.asarray(neighbour.actions, dtype=np.float32)
        if actions.shape != (self.horizon, self.config.action_dim):
            raise ValueError(
                f"a neighbour's action chunk is {actions.shape}, the model "
                f"reads ({self.horizon}, {self.config.action_dim})"
            )
        return self.ckpt.norm.actions.normalize(actions)

    def _neighbour_features(self, neighbour: NeighbourLike) -> np.ndarray:
        cfg = self.config
        wanted = (cfg.cameras, cfg.stored_feature_dim)
        features = neighbour.policy_features
        if features is None or np.shape(features) != wanted:
            raise ValueError(
                f"a retrieved step has policy features of shape {np.shape(features)}, the "
                f"checkpoint wants {wanted}; the store must embed demos with this "
                "checkpoint's front end (Predictor.encode_steps)"
            )
        return np.asarray(features, np.float32)

    def _context(
        self, queries: list[QueryLike], neighbours: list[list[NeighbourLike]]
    ) -> tuple[Context, list[list[NeighbourLike]]]:
        cfg, k = self.config, self.config.num_neighbours
        used = []
        for found in neighbours:
            if k and not found:
                raise ValueError("the RICL policy needs at least one demo step in the task")
            used.append(list(found[:k]) + [found[:k][-1]] * max(0, k - len(found)) if k else [])
        images = np.stack(
            [prepare_images([im[None] for im in q.images], cfg.image_size)[0] for q in queries]
        )
        groups = [[*u, q] for u, q in zip(used, queries, strict=True)]
        prompts = np.stack([np.stack(self._prompts([g.prompt for g in grp])) for grp in groups])
        states = np.stack(
            [self.ckpt.norm.state.normalize(np.stack([g.state for g in grp])) for grp in groups]
        )
        shape = (len(queries), k)
        stored = np.stack([[self._neighbour_features(n) for n in u] for u in used]) if k else (
            np.zeros((*shape, cfg.cameras, cfg.stored_feature_dim), np.float32)
        )  # fmt: skip
        features = np.ascontiguousarray(stored[..., : cfg.feature_dim])
        step_cues = stored[..., cfg.feature_dim :]
        cues = torch.from_numpy(cue.cue_inputs(images, step_cues)) if cfg.object_cue else None
        colours = torch.from_numpy(cue.stored_grasp_colours(step_cues)) if cfg.object_cue else None
        chunks = np.stack([[self._neighbour_chunk(n) for n in u] for u in used]) if k else (
            np.zeros((*shape, cfg.horizon, cfg.action_dim), np.float32)
        )  # fmt: skip
        context = Context(
            query_images=torch.from_numpy(images),
            neighbour_features=torch.from_numpy(features),
            prompts=torch.from_numpy(prompts),
            states=self._states(states),
            neighbour_chunks=torch.from_numpy(chunks.astype(np.float32)),
            query_actions=torch.full((len(queries), 1), cfg.bos_id, dtype=torch.long),
            cues=cues,
            grasp_colours=colours,
        )
        return context, used

    def _states(self, states: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(states.astype(np.float32))
        if self.hide_joints:
            tensor[:, -1] = hide_joints(tensor[:, -1])
        return tensor

    @torch.inference_mode()
    def predict(
        self, queries: list[QueryLike], neighbours: list[list[NeighbourLike]]
    ) -> list[Prediction]:
        """One prediction per query; ``neighbours[i]`` nearest first (ignored by a base model)."""
        if len(queries) != len(neighbours):
            raise ValueError(f"{len(queries)} queries but {len(neighbours)} neighbour lists")
        if not queries:
            return []
        context, used = self._context(queries, neighbours)
        distances = np.array([u[0].distance if u else 0.0 for u in used], dtype=np.float32)
        weights = (
            interpolation_weight(distances, self.ckpt.meta.d_max or 1.0, self.interpolation_lambda)
            if self.interpolates
            else np.zeros(len(queries), dtype=np.float32)
        )
        nearest = [float(u[0].distance) if u else None for u in used]
        if self.head == "chunk":
            return self._predict_chunks(context, weights, nearest)
        return self._predict_tokens(context, used, weights, nearest)

    def _predict_chunks(
        self, context: Context, weights: np.ndarray, nearest: list[float | None]
    ) -> list[Prediction]:
        network, follow = self.model.predict_gated_chunk(context)
        gates = [None] * len(network) if follow is None else follow.tolist()
        differs: list[float | None] = [None] * len(network)
        served = network
        if self.config.num_neighbours:
            neighbour = context.neighbour_chunks[:, 0].float()
            differs = (network - neighbour).abs().mean(dim=(1, 2)).tolist()
            served = interpolated_chunk(network, neighbour, torch.from_numpy(weights))
        results = []
        for i, chunk in enumerate(served.clamp(-1.0, 1.0).numpy()):
            actions = self.ckpt.norm.actions.unnormalize(chunk)
            w = float(weights[i])
            results.append(
                Prediction(actions, "chunk", [], True, "", w, nearest[i], differs[i], gates[i])
            )
        return results

    def _predict_tokens(
        self,
        context: Context,
        used: list[list[NeighbourLike]],
        weights: np.ndarray,
        nearest: list[float | None],
    ) -> list[Prediction]:
        cfg = self.config
        tables = None
        if self.interpolates:
            rows = [self._copy_table(c) for c in context.neighbour_chunks[:, 0].numpy()]
            tables = pad_tokens(rows, max(len(r) for r in rows), cfg.eos_id)
        decoded = self.model.generate(
            context,
            tables,
            torch.from_numpy(weights) if tables is not None else None,
            self.grammar,
            self.draft if len(weights) and weights.min() >= self.draft_min_weight else 0,
        )
        return [
            self._finish(
                row.tolist(),
                float(w),
                distance,
                float(differs) if cfg.num_neighbours else None,
            )
            for row, w, distance, differs in zip(
                decoded.tokens, weights, nearest, decoded.differs_from_copy, strict=True
            )
        ]

    def _copy_table(self, chunk: np.ndarray) -> list[int]:
        """The nearest neighbour's copy table (model.decoding), cached by its normalised
        chunk: consecutive queries of a robot mostly retrieve the same few demo steps."""
        key = np.ascontiguousarray(chunk, dtype=np.float32).tobytes()
        with self._copy_tables_lock:  # inference workers share the predictor
            table = self._copy_tables.get(key)
            if table is not None:
                self._copy_tables.move_to_end(key)
                return table
        tokenizer = self.ckpt.tokenizer
        table = copy_table(tokenizer, tokenizer.encode(chunk), self.config.eos_id).tolist()
        with self._copy_tables_lock:
            self._copy_tables[key] = table
            if len(self._copy_tables) > COPY_TABLE_CACHE_SIZE:
                self._copy_tables.popitem(last=False)
        return table

    def _finish(
        self, row: list[int], weight: float, distance: float | None, differs: float | None
    ) -> Prediction:
        cfg = self.config
        ended = cfg.eos_id in row
        tokens = row[: row.index(cfg.eos_id)] if ended else row
        decoded = self.ckpt.tokenizer.decode(tokens)
        problem = decoded.problem
        if not ended:
            problem = "; ".join(
                filter(
                    None, [f"no end token within {cfg.max_action_tokens} action tokens", problem]
                )
            )
        if problem:
            log.warning("FAST decoding repaired a malformed action sequence: %s", problem)
        actions = self.ckpt.norm.actions.unnormalize(np.clip(decoded.chunk, -1.0, 1.0))
        return Prediction(
            actions, "tokens", tokens, not problem, problem, weight, distance, differs
        )
