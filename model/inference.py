"""Batched prediction from a checkpoint: the pipeline a policy runs, one named step each.

    normalise state -> prompt inputs (cached) -> neighbours' chunks to FAST tokens
    -> transformer with KV-cache greedy decoding under FAST's length grammar
       (+ interpolation, aligned by coefficient) -> FAST decode
    -> unnormalise actions

Inputs are duck-typed (anything with the attributes below), so the server can
pass its own Query / Neighbour objects without this package importing the server.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from model.batch import Sample, collate
from model.checkpoint import Checkpoint, load_checkpoint
from model.decoding import ActionGrammar, copy_table
from model.interpolation import interpolation_weight
from model.text import prompt_inputs

log = logging.getLogger(__name__)


class QueryLike(Protocol):
    features: np.ndarray  # (3, tokens, dim) float32
    state: np.ndarray  # (8,)
    prompt: str


class NeighbourLike(Protocol):
    distance: float
    actions: np.ndarray  # (horizon, 8) raw chunk from the neighbour's step
    state: np.ndarray  # (8,)
    features: np.ndarray  # (3, tokens, dim)
    prompt: str


@dataclass
class Prediction:
    actions: np.ndarray  # (horizon, 8) float32, unnormalised
    tokens: list[int]  # the FAST tokens decoded (EOS excluded)
    decode_ok: bool
    decode_problem: str  # empty when decode_ok
    interpolation_weight: float  # w of the nearest neighbour; 0.0 without the layer
    nearest_distance: float | None


class Predictor:
    def __init__(self, ckpt: Checkpoint, interpolation_lambda: float | None = None) -> None:
        if interpolation_lambda is not None and interpolation_lambda <= 0:
            raise ValueError(f"interpolation_lambda must be positive, got {interpolation_lambda}")
        self.ckpt = ckpt
        self._lambda_override = interpolation_lambda
        self.config = ckpt.config
        self.model = ckpt.model.eval()
        self._prompt_cache: dict[str, np.ndarray] = {}
        self.grammar = ActionGrammar.for_tokenizer(ckpt.tokenizer, ckpt.config)

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> Predictor:
        return cls(load_checkpoint(path))

    @property
    def horizon(self) -> int:
        return self.ckpt.meta.horizon

    def _prompts(self, prompts: list[str]) -> list[np.ndarray]:
        missing = sorted({p for p in prompts if p not in self._prompt_cache})
        if missing:
            values = prompt_inputs(missing, self.config.prompt_encoder, self.ckpt.words)
            self._prompt_cache.update(zip(missing, values, strict=True))
        return [self._prompt_cache[p] for p in prompts]

    def _check_features(self, features: np.ndarray, what: str) -> np.ndarray:
        cfg = self.config
        wanted = (cfg.cameras, cfg.image_tokens, cfg.image_token_dim)
        if features.shape != wanted:
            raise ValueError(
                f"{what} features have shape {features.shape}, the checkpoint "
                f"wants {wanted} ({self.ckpt.meta.encoder_id})"
            )
        return features

    @property
    def interpolation_lambda(self) -> float:
        """The override, else the checkpoint's calibrated lambda, else its training lambda."""
        for lam in (self._lambda_override, self.ckpt.meta.serve_lambda):
            if lam is not None:
                return lam
        return self.config.interpolation_lambda

    def _neighbour_tokens(self, neighbour: NeighbourLike) -> list[int]:
        actions = np.asarray(neighbour.actions, dtype=np.float32)
        if actions.shape != (self.horizon, self.ckpt.tokenizer.dim):
            raise ValueError(
                f"a neighbour's action chunk is {actions.shape}, the model "
                f"reads ({self.horizon}, {self.ckpt.tokenizer.dim})"
            )
        return self.ckpt.tokenizer.encode(self.ckpt.norm.actions.normalize(actions))

    def _sample(self, query: QueryLike, found: list[NeighbourLike]) -> Sample:
        k = self.config.num_neighbours
        if k and not found:
            raise ValueError("the RICL policy needs at least one demo step in the task")
        used = list(found[:k]) + [found[:k][-1]] * max(0, k - len(found)) if k else []
        groups = [*used, query]
        prompts = self._prompts([g.prompt for g in groups])
        features = np.stack(
            [self._check_features(np.asarray(g.features, np.float32), "image") for g in groups]
        )
        states = self.ckpt.norm.state.normalize(np.stack([np.asarray(g.state) for g in groups]))
        tokens = [self._neighbour_tokens(n) for n in used]
        return Sample(
            features,
            np.stack(prompts),
            states,
            tokens,
            float(used[0].distance) if used else 0.0,
            copy_tokens=(
                copy_table(self.ckpt.tokenizer, tokens[0], self.config.eos_id).tolist()
                if tokens and self.config.interpolation
                else None
            ),
        )

    @torch.inference_mode()
    def predict(
        self, queries: list[QueryLike], neighbours: list[list[NeighbourLike]]
    ) -> list[Prediction]:
        """One prediction per query; ``neighbours[i]`` nearest first (ignored by a base model)."""
        if len(queries) != len(neighbours):
            raise ValueError(f"{len(queries)} queries but {len(neighbours)} neighbour lists")
        if not queries:
            return []
        cfg = self.config
        samples = [self._sample(q, n) for q, n in zip(queries, neighbours, strict=True)]
        batch = collate(samples, cfg, training=False)
        interpolate = cfg.interpolation and cfg.num_neighbours > 0
        weights = (
            interpolation_weight(
                batch.distance.numpy(), self.ckpt.meta.d_max, self.interpolation_lambda
            )
            if interpolate
            else np.zeros(len(samples), dtype=np.float32)
        )
        tokens = self.model.generate(
            batch.context,
            batch.copy_tokens if interpolate else None,
            torch.from_numpy(weights) if interpolate else None,
            self.grammar,
        )
        return [
            self._finish(row.tolist(), float(w), s.nearest_distance if cfg.num_neighbours else None)
            for row, w, s in zip(tokens, weights, samples, strict=True)
        ]

    def _finish(self, row: list[int], weight: float, distance: float | None) -> Prediction:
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
        return Prediction(actions, tokens, not problem, problem, weight, distance)
