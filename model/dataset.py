"""Every step of every demo as a training query, with its retrieved groups."""

from __future__ import annotations

import numpy as np

from model.batch import Sample
from model.data import DemoRecord, Neighbours, step_chunks
from model.decoding import aligned_copies
from model.fast import FastTokenizer
from model.normalize import NormStats


class TrainingSet:
    """Row r = step t of demo i (demos in order); ``sample(r)`` builds its context."""

    def __init__(
        self,
        demos: list[DemoRecord],
        neighbours: Neighbours | None,
        k: int,
        norm: NormStats,
        tokenizer: FastTokenizer,
        prompt_inputs: dict[str, np.ndarray],
        eos_id: int | None = None,
    ) -> None:
        """``eos_id`` given: the interpolation layer's copies are aligned by coefficient
        (model.decoding); None: by token index."""
        if k and neighbours is None:
            raise ValueError(f"{k} neighbours per query requested but none were computed")
        self.demos = demos
        self.neighbours = neighbours
        self.k = k
        self.states = [norm.state.normalize(d.state) for d in demos]
        chunks = step_chunks(demos, tokenizer.horizon)
        self.tokens = [
            [tokenizer.encode(c) for c in norm.actions.normalize(chunk)] for chunk in chunks
        ]
        self.prompt_inputs = prompt_inputs  # keyed by prompt string
        self.tokenizer = tokenizer
        self.eos_id = eos_id
        lengths = [d.length for d in demos]
        self.offsets = np.cumsum([0, *lengths])
        self.demo_of_row = np.repeat(np.arange(len(demos)), lengths)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def token_lengths(self) -> np.ndarray:
        return np.array([len(t) for per_demo in self.tokens for t in per_demo])

    def _group(self, demo: int, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.demos[demo]
        return d.features[step], self.prompt_inputs[d.prompt], self.states[demo][step]

    def sample(self, row: int) -> Sample:
        demo = int(self.demo_of_row[row])
        step = row - int(self.offsets[demo])
        groups, neighbour_tokens, nearest = [], [], 0.0
        if self.k:
            assert self.neighbours is not None
            for j in range(self.k):
                n_demo, n_step = self.neighbours.demo[row, j], self.neighbours.step[row, j]
                groups.append(self._group(int(n_demo), int(n_step)))
                neighbour_tokens.append(self.tokens[n_demo][n_step])
            nearest = float(self.neighbours.distance[row, 0])
        groups.append(self._group(demo, step))
        features, prompts, states = (np.stack(parts) for parts in zip(*groups, strict=True))
        return Sample(
            features,
            prompts,
            states,
            neighbour_tokens,
            nearest,
            query_tokens=self.tokens[demo][step],
            copy_tokens=self._copies(neighbour_tokens, self.tokens[demo][step]),
        )

    def _copies(self, neighbour_tokens: list[list[int]], query: list[int]) -> list[int] | None:
        if not neighbour_tokens or self.eos_id is None:
            return None
        return aligned_copies(self.tokenizer, neighbour_tokens[0], query, self.eos_id)
