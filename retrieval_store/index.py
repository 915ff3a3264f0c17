"""An exact FAISS L2 index over demo steps, remembering which (demo, step) each row is."""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np


@dataclass(frozen=True)
class Hit:
    row: int  # row in the index = position in the concatenated steps
    demo: int  # position of the demo in the order it was added
    step: int
    distance: float  # L2 (not squared)


class StepIndex:
    """Exact L2 search over per-step embeddings of several demos.

    Built once from all rows (no incremental mutation): a buffer that changes builds
    a new index, so readers holding the old one are never disturbed.
    """

    def __init__(self, embeddings_per_demo: list[np.ndarray]) -> None:
        lengths = [len(e) for e in embeddings_per_demo]
        self.dim = embeddings_per_demo[0].shape[1] if embeddings_per_demo else 0
        self.demo_of_row = np.repeat(np.arange(len(lengths)), lengths)
        self.step_of_row = (
            np.concatenate([np.arange(n) for n in lengths])
            if lengths
            else (np.zeros(0, dtype=np.int64))
        )
        self._index = faiss.IndexFlatL2(max(self.dim, 1))
        if lengths:
            self._index.add(
                np.ascontiguousarray(np.concatenate(embeddings_per_demo), dtype=np.float32)
            )

    def __len__(self) -> int:
        return self._index.ntotal

    def search(
        self,
        queries: np.ndarray,
        k: int,
        exclude_demo: np.ndarray | None = None,
    ) -> list[list[Hit]]:
        """k nearest rows per query, nearest first; rows of `exclude_demo[i]` skipped for query i.

        Returns fewer than k hits only when the index holds fewer eligible rows.
        """
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        if queries.ndim != 2 or queries.shape[1] != self.dim:
            raise ValueError(f"queries must be (N, {self.dim}), got {queries.shape}")
        if len(self) == 0:
            return [[] for _ in queries]
        fetch = k
        if exclude_demo is not None:
            fetch = k + int(np.bincount(self.demo_of_row).max())
        fetch = min(fetch, len(self))
        squared, rows = self._index.search(queries, fetch)
        results = []
        for i in range(len(queries)):
            hits = []
            for sq, row in zip(squared[i], rows[i], strict=True):
                if row < 0:
                    break
                demo = int(self.demo_of_row[row])
                if exclude_demo is not None and demo == exclude_demo[i]:
                    continue
                hits.append(
                    Hit(int(row), demo, int(self.step_of_row[row]), float(np.sqrt(max(sq, 0.0))))
                )
                if len(hits) == k:
                    break
            results.append(hits)
        return results
