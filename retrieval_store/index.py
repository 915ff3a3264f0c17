"""L2 k-NN over demo steps, remembering which (demo, step) each row is.

A 20-demo task holds ~2000 steps of 5120-d embeddings: 40 MB, so an exhaustive
scan is memory-bound (~2 ms here). Instead a FAISS flat index runs over a fixed
128-d Gaussian random projection of the rows (a Johnson-Lindenstrauss sketch,
4 MB), and its nearest `candidates` rows are re-ranked by their exact L2
distance. Returned distances are exact; the neighbour set equals the exhaustive
one unless a true neighbour falls outside the sketch's candidates (recall is
measured in tests/test_index.py and benchmarks/bench_serving.py). Small indexes
(or ``exact=True``) scan exhaustively.
"""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np

SKETCH_DIM = 128
CANDIDATES = 32


@dataclass(frozen=True)
class Hit:
    row: int  # row in the index = position in the concatenated steps
    demo: int  # position of the demo in the order it was added
    step: int
    distance: float  # exact L2 (not squared)


def _projection(dim: int, sketch_dim: int) -> np.ndarray:
    """The same matrix for every index of this width (seeded), so sketches are comparable."""
    rng = np.random.default_rng(dim * 1_000_003 + sketch_dim)
    return (rng.standard_normal((dim, sketch_dim)) / np.sqrt(sketch_dim)).astype(np.float32)


class StepIndex:
    """k-NN over per-step embeddings of several demos; immutable once built.

    A buffer that changes builds a new index, so readers holding the old one are
    never disturbed.
    """

    def __init__(
        self,
        embeddings_per_demo: list[np.ndarray],
        exact: bool = False,
        sketch_dim: int = SKETCH_DIM,
        candidates: int = CANDIDATES,
    ) -> None:
        lengths = [len(e) for e in embeddings_per_demo]
        self.dim = embeddings_per_demo[0].shape[1] if embeddings_per_demo else 0
        self.demo_of_row = np.repeat(np.arange(len(lengths)), lengths)
        self.step_of_row = (
            np.concatenate([np.arange(n) for n in lengths])
            if lengths
            else np.zeros(0, dtype=np.int64)
        )
        self._rows = (
            np.ascontiguousarray(np.concatenate(embeddings_per_demo), dtype=np.float32)
            if lengths
            else np.zeros((0, max(self.dim, 1)), np.float32)
        )
        self.candidates = candidates
        self.sketch_dim = sketch_dim
        self.sketched = not exact and self.dim > 2 * sketch_dim and len(self._rows) > candidates
        projection = _projection(self.dim, sketch_dim) if self.sketched else None
        # Stored transposed: (sketch, dim) @ query is a fast GEMV; query @ (dim, sketch) is not.
        self._projection_t = np.ascontiguousarray(projection.T) if self.sketched else None
        searched = self._rows @ projection if self.sketched else self._rows
        self._index = faiss.IndexFlatL2(searched.shape[1])
        self._index.add(np.ascontiguousarray(searched))

    def __len__(self) -> int:
        return len(self._rows)

    def describe(self) -> dict[str, int | str]:
        """What was built: a FAISS IndexFlatL2 over the sketch whose candidates are
        re-ranked exactly ("sketch+rerank"), or over the rows themselves ("exhaustive")."""
        described: dict[str, int | str] = {
            "type": "sketch+rerank" if self.sketched else "exhaustive",
            "dim": self.dim,
            "rows": len(self),
        }
        if self.sketched:
            described.update(sketch_dim=self.sketch_dim, candidates=self.candidates)
        return described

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
        fetch = k if exclude_demo is None else k + int(np.bincount(self.demo_of_row).max())
        if self.sketched:
            fetch = max(self.candidates, 4 * fetch)
        fetch = min(fetch, len(self))
        searched = np.stack([self._projection_t @ q for q in queries]) if self.sketched else queries
        _, rows = self._index.search(np.ascontiguousarray(searched), fetch)
        return [
            self._rank(query, row_ids, k, None if exclude_demo is None else exclude_demo[i])
            for i, (query, row_ids) in enumerate(zip(queries, rows, strict=True))
        ]

    def _rank(
        self, query: np.ndarray, row_ids: np.ndarray, k: int, excluded: int | None
    ) -> list[Hit]:
        row_ids = row_ids[row_ids >= 0]
        if excluded is not None:
            row_ids = row_ids[self.demo_of_row[row_ids] != excluded]
        diff = self._rows[row_ids] - query
        distances = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        order = np.argsort(distances, kind="stable")[:k]
        return [
            Hit(
                int(row_ids[o]),
                int(self.demo_of_row[row_ids[o]]),
                int(self.step_of_row[row_ids[o]]),
                float(distances[o]),
            )
            for o in order
        ]
