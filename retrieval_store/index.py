"""L2 k-NN over demo steps, remembering which (demo, step) each row is.

A 20-demo task holds ~2000 steps of 5120-d embeddings: 40 MB, so an exhaustive
scan is memory-bound (~2 ms here). Instead a FAISS index runs over a fixed
128-d Gaussian random projection of the rows (a Johnson-Lindenstrauss sketch,
512 bytes a step), and its nearest `candidates` rows are re-ranked by their exact L2
distance. Returned distances are exact; the neighbour set equals the exhaustive
one unless a true neighbour falls outside the sketch's candidates (recall is
measured in tests/test_index.py and benchmarks/bench_serving.py). Small indexes
(or ``exact=True``) scan exhaustively.

The index over the sketch is chosen by size: a flat (exact) scan up to
``approximate_from`` rows, an inverted file (IVF, ~4 sqrt(N) lists, ``nprobe`` of them
searched) from there, where a flat scan of the sketch would cost several ms
(benchmarks/bench_retrieval_scale.py). The rows themselves are not copied: re-ranking
reads the candidates from the per-demo arrays the caller passed (the store's float16
features), so a stored step costs the index its sketch and its place in the FAISS index.
"""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np

SKETCH_DIM = 128
CANDIDATES = 32
APPROXIMATE_FROM = 100_000  # rows from which the sketch is searched by an IVF index
NPROBE = 32  # inverted lists an IVF search visits
TRAIN_PER_LIST = 40  # sketch rows per IVF list used to train its centroids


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
    never disturbed. ``previous``: an index over some of the same demo arrays (or views
    of the same rows), whose sketches are reused instead of projecting those rows again.
    """

    def __init__(
        self,
        embeddings_per_demo: list[np.ndarray],
        exact: bool = False,
        sketch_dim: int = SKETCH_DIM,
        candidates: int = CANDIDATES,
        approximate_from: int = APPROXIMATE_FROM,
        nprobe: int = NPROBE,
        previous: StepIndex | None = None,
    ) -> None:
        lengths = [len(e) for e in embeddings_per_demo]
        self.dim = embeddings_per_demo[0].shape[1] if embeddings_per_demo else 0
        self.demo_of_row = np.repeat(np.arange(len(lengths)), lengths)
        self.step_of_row = (
            np.concatenate([np.arange(n) for n in lengths])
            if lengths
            else np.zeros(0, dtype=np.int64)
        )
        self._demos = [np.asarray(e) for e in embeddings_per_demo]
        self._row_dtype = np.result_type(*self._demos) if self._demos else np.dtype(np.float32)
        # float16 rows are widened by FAISS's SIMD decoder: numpy's astype took ~2.5x as long
        self._fp16 = (
            faiss.ScalarQuantizer(self.dim, faiss.ScalarQuantizer.QT_fp16)
            if self._row_dtype == np.float16
            else None
        )
        self.candidates = candidates
        self.sketch_dim = sketch_dim
        self.sketched = not exact and self.dim > 2 * sketch_dim and len(self) > candidates
        self._projection_t = None
        self._sketch: list[np.ndarray] = []
        if self.sketched:
            # Stored transposed: (sketch, dim) @ query is a fast GEMV; query @ (dim, sketch) is not.
            self._projection_t = np.ascontiguousarray(_projection(self.dim, sketch_dim).T)
            searched = np.concatenate(self._sketch_demos(previous))
            # one copy of the sketch kept beside FAISS's: per-demo views into it
            self._sketch = np.split(searched, np.cumsum(lengths)[:-1])
        else:
            searched = (
                np.concatenate(self._demos).astype(np.float32)
                if lengths
                else np.zeros((0, max(self.dim, 1)), np.float32)
            )
        self.approximate = self.sketched and len(self) >= approximate_from
        self.nprobe = nprobe
        self._index = (
            _ivf(searched, nprobe) if self.approximate else faiss.IndexFlatL2(searched.shape[1])
        )
        self._index.add(np.ascontiguousarray(searched))

    def _sketch_demos(self, previous: StepIndex | None) -> list[np.ndarray]:
        """Each demo's sketch: the previous index's where it had the same rows."""
        known = {}
        if previous is not None and previous.sketched and previous.sketch_dim == self.sketch_dim:
            known = {_memory(a): s for a, s in zip(previous._demos, previous._sketch, strict=True)}
        sketches = [known.get(_memory(a)) for a in self._demos]
        return [
            self._project(a) if s is None else s for a, s in zip(self._demos, sketches, strict=True)
        ]

    def _project(self, rows: np.ndarray, block: int = 8192) -> np.ndarray:
        """(n, dim) rows of any float type -> (n, sketch_dim) float32, a block at a time."""
        out = np.empty((len(rows), self.sketch_dim), np.float32)
        for i in range(0, len(rows), block):
            out[i : i + block] = np.asarray(rows[i : i + block], np.float32) @ self._projection_t.T
        return out

    def __len__(self) -> int:
        return len(self.demo_of_row)

    def describe(self) -> dict[str, int | str]:
        """What was built: a FAISS IndexFlatL2 over the sketch whose candidates are
        re-ranked exactly ("sketch+rerank"), the same with an IVF index over the sketch
        ("sketch-ivf+rerank"), or a flat index over the rows themselves ("exhaustive")."""
        kind = "sketch-ivf+rerank" if self.approximate else "sketch+rerank"
        described: dict[str, int | str] = {
            "type": kind if self.sketched else "exhaustive",
            "dim": self.dim,
            "rows": len(self),
        }
        if self.sketched:
            described.update(sketch_dim=self.sketch_dim, candidates=self.candidates)
        if self.approximate:
            described.update(lists=self._index.nlist, nprobe=self.nprobe)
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
        diff = self._rows(row_ids)
        diff -= query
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

    def _rows(self, row_ids: np.ndarray) -> np.ndarray:
        """The rows ``row_ids`` as one (n, dim) float32 block (gathered, then widened)."""
        block = np.empty((len(row_ids), self.dim), self._row_dtype)
        demos, steps = self.demo_of_row[row_ids].tolist(), self.step_of_row[row_ids].tolist()
        for n, (demo, step) in enumerate(zip(demos, steps, strict=True)):
            block[n] = self._demos[demo][step]
        if self._fp16 is not None:
            return self._fp16.decode(block.view(np.uint8))
        return block.astype(np.float32)


def _ivf(sketch: np.ndarray, nprobe: int) -> faiss.IndexIVFFlat:
    """An inverted-file index over the sketch, its centroids trained on a seeded sample."""
    lists = max(1, int(4 * np.sqrt(len(sketch))))
    lists = min(lists, len(sketch) // TRAIN_PER_LIST or 1)
    quantizer = faiss.IndexFlatL2(sketch.shape[1])
    index = faiss.IndexIVFFlat(quantizer, sketch.shape[1], lists)
    sample = np.random.default_rng(0).choice(
        len(sketch), min(len(sketch), lists * TRAIN_PER_LIST), replace=False
    )
    index.train(np.ascontiguousarray(sketch[np.sort(sample)]))
    index.nprobe = min(nprobe, lists)
    return index  # faiss's wrapper keeps the quantizer alive with the index


def _memory(rows: np.ndarray) -> tuple[int, tuple[int, ...], tuple[int, ...], str]:
    """Where an array's data lives: the same for every view of the same rows. Unique while
    the array is alive (the previous index holds its arrays while a new one is built)."""
    return rows.__array_interface__["data"][0], rows.shape, rows.strides, rows.dtype.str
