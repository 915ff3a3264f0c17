"""The step index: exact distances, neighbour sets matching a brute-force scan."""

from __future__ import annotations

import numpy as np

from retrieval_store.index import StepIndex


def trajectories(demos: int = 20, steps: int = 100, dim: int = 5120, seed: int = 0):
    """Smooth random walks, like per-step image embeddings along demos."""
    rng = np.random.default_rng(seed)
    start = np.abs(rng.normal(size=(demos, 1, dim)))
    walk = np.cumsum(rng.normal(scale=0.05, size=(demos, steps, dim)), axis=1)
    return [d.astype(np.float32) for d in start + walk], rng


def brute_force(rows: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    return np.argsort(np.linalg.norm(rows - query, axis=1), kind="stable")[:k]


def test_sketched_search_matches_brute_force() -> None:
    demos, rng = trajectories()
    index = StepIndex(demos)
    assert index.sketched
    rows = np.concatenate(demos)
    queries = rows[rng.integers(0, len(rows), 100)] + rng.normal(scale=0.05, size=(100, 5120))
    found = index.search(queries.astype(np.float32), k=4)
    recall = np.mean(
        [
            len({h.row for h in hits} & set(brute_force(rows, q, 4))) / 4
            for q, hits in zip(queries, found, strict=True)
        ]
    )
    assert recall >= 0.99
    for q, hits in zip(queries[:10], found[:10], strict=True):
        exact = [float(np.linalg.norm(rows[h.row] - q)) for h in hits]
        np.testing.assert_allclose([h.distance for h in hits], exact, rtol=1e-4)
        assert exact == sorted(exact)


def test_exact_mode_and_demo_exclusion() -> None:
    demos, _ = trajectories(demos=4, steps=30, dim=64)
    index = StepIndex(demos, exact=True)
    rows = np.concatenate(demos)
    query = demos[2][7]
    hits = index.search(query[None], k=3)[0]
    assert (hits[0].demo, hits[0].step, hits[0].distance) == (2, 7, 0.0)
    assert [h.row for h in hits] == list(brute_force(rows, query, 3))
    others = index.search(query[None], k=3, exclude_demo=np.array([2]))[0]
    assert len(others) == 3 and all(h.demo != 2 for h in others)
    assert StepIndex([]).search(np.zeros((1, 0), np.float32), 4) == [[]]


def recall_at_4(index: StepIndex, rows: np.ndarray, queries: np.ndarray) -> float:
    found = index.search(queries.astype(np.float32), k=4)
    return float(
        np.mean(
            [
                len({h.row for h in hits} & set(brute_force(rows, q, 4))) / 4
                for q, hits in zip(queries, found, strict=True)
            ]
        )
    )


def test_the_index_type_switches_at_the_threshold() -> None:
    demos, _ = trajectories(demos=10, steps=50, dim=512)  # 500 rows
    assert StepIndex(demos, approximate_from=501).describe()["type"] == "sketch+rerank"
    described = StepIndex(demos, approximate_from=500).describe()
    assert described["type"] == "sketch-ivf+rerank" and described["lists"] >= 1
    assert StepIndex(demos, exact=True, approximate_from=0).describe()["type"] == "exhaustive"


def test_approximate_search_keeps_recall_and_exact_distances() -> None:
    demos, rng = trajectories(demos=40, steps=100, dim=512)  # 4000 rows
    index = StepIndex(demos, approximate_from=1000)
    assert index.approximate
    rows = np.concatenate(demos)
    queries = rows[rng.integers(0, len(rows), 60)] + rng.normal(scale=0.05, size=(60, 512))
    assert recall_at_4(index, rows, queries) >= 0.95
    hits = index.search(queries[:5].astype(np.float32), k=4)
    for q, found in zip(queries[:5], hits, strict=True):
        exact = [float(np.linalg.norm(rows[h.row] - q)) for h in found]
        np.testing.assert_allclose([h.distance for h in found], exact, rtol=1e-4)


def test_a_rebuild_projects_only_the_new_demo_and_reads_float16_rows(monkeypatch) -> None:
    demos, _ = trajectories(demos=3, steps=40, dim=512)
    demos = [d.astype(np.float16) for d in demos]
    old = StepIndex(demos[:2])
    projected = []
    project = StepIndex._project
    monkeypatch.setattr(
        StepIndex, "_project", lambda s, rows: projected.append(rows) or project(s, rows)
    )
    new = StepIndex(demos, previous=old)
    assert len(projected) == 1 and projected[0] is demos[2]
    np.testing.assert_array_equal(new._sketch[0], old._sketch[0])
    query = demos[2][7].astype(np.float32)
    hit = new.search(query[None], k=1)[0][0]
    assert (hit.demo, hit.step, hit.distance) == (2, 7, 0.0)


def test_float16_rows_rerank_to_the_exact_float32_distances() -> None:
    """The store's rows are float16: re-ranking widens them (FAISS's decoder) with no loss,
    so distances equal numpy's over the same rows widened by astype."""
    demos, rng = trajectories(demos=6, steps=50, dim=1024)
    demos = [d.astype(np.float16) for d in demos]
    index = StepIndex(demos)
    assert index.sketched
    rows = np.concatenate(demos).astype(np.float32)
    queries = rows[rng.integers(0, len(rows), 20)] + rng.normal(scale=0.05, size=(20, 1024))
    for query, hits in zip(queries, index.search(queries.astype(np.float32), k=4), strict=True):
        wanted = np.linalg.norm(rows[[h.row for h in hits]] - query.astype(np.float32), axis=1)
        np.testing.assert_allclose([h.distance for h in hits], wanted, rtol=1e-6)
        assert [h.row for h in hits] == list(brute_force(rows, query.astype(np.float32), 4))
