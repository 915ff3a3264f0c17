"""k-NN at scale: the store's StepIndex at 10k .. 1M stored steps of served-size features.

    python -m benchmarks.bench_retrieval_scale [--sizes 10000,100000,1000000] [--dim 5120] \
        [--queries 100] [--nprobe 8,16,32,64] [--features /tmp/retrieval-scale.f16]

Synthetic features: per demo of 100 steps a smooth random walk in ``--dim`` (5120 = the
served top-camera embedding, 4 x 1280 EfficientNet-Lite0 tokens), float16 as the store
keeps them, written to a memory-mapped file (1M x 5120 x 2 bytes = 10 GB; the index reads
its re-rank candidates from it, as it reads the store's in-memory arrays). Queries are
stored steps plus noise.

Per size (the first N steps): the index the store builds up to APPROXIMATE_FROM rows
(FAISS IndexFlatL2 over the 128-d sketch, candidates re-ranked exactly) and the one it
builds from there (an IVF over the sketch, for each ``--nprobe``); single-query search
latency p50/p99 and recall@4 against exact search (a brute-force L2 scan over the full
rows, streamed from the file; its time per query is reported too); the index's memory
per stored step. Build times include training the IVF, not the sketch (made once).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import faiss
import numpy as np

from retrieval_store.index import APPROXIMATE_FROM, StepIndex

STEPS_PER_DEMO = 100
BLOCK = 8192  # rows per block of the exact scan


def write_features(path: Path, rows: int, dim: int, seed: int = 0) -> np.memmap:
    """(rows, dim) float16 smooth random walks, STEPS_PER_DEMO per demo, in a file."""
    if path.exists() and path.stat().st_size == rows * dim * 2:
        return np.memmap(path, np.float16, "r", shape=(rows, dim))
    out = np.memmap(path, np.float16, "w+", shape=(rows, dim))
    rng = np.random.default_rng(seed)
    for start in range(0, rows, STEPS_PER_DEMO):
        steps = min(STEPS_PER_DEMO, rows - start)
        walk = np.abs(rng.normal(size=(1, dim))) + np.cumsum(
            rng.normal(scale=0.05, size=(steps, dim)), axis=0
        )
        out[start : start + steps] = walk
    out.flush()
    return np.memmap(path, np.float16, "r", shape=(rows, dim))


def exact_neighbours(features: np.ndarray, rows: int, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) row ids of the true k nearest among the first ``rows``, by a blocked scan."""
    best_d = np.full((len(queries), k), np.inf, np.float32)
    best_i = np.zeros((len(queries), k), np.int64)
    q_norm = np.einsum("ij,ij->i", queries, queries)
    for start in range(0, rows, BLOCK):
        block = np.asarray(features[start : min(rows, start + BLOCK)], np.float32)
        r_norm = np.einsum("ij,ij->i", block, block)
        d = r_norm[None] - 2 * (queries @ block.T) + q_norm[:, None]
        ids = np.broadcast_to(start + np.arange(len(block)), d.shape)
        both_d, both_i = np.concatenate([best_d, d], 1), np.concatenate([best_i, ids], 1)
        order = np.argsort(both_d, axis=1, kind="stable")[:, :k]
        best_d, best_i = np.take_along_axis(both_d, order, 1), np.take_along_axis(both_i, order, 1)
    return best_i


def search_latency(index: StepIndex, queries: np.ndarray) -> tuple[dict, list[set[int]]]:
    index.search(queries[:5], k=4)  # warm-up
    times, found = [], []
    for q in queries:
        start = time.perf_counter()
        hits = index.search(q[None], k=4)[0]
        times.append((time.perf_counter() - start) * 1e3)
        found.append({h.row for h in hits})
    p50, p99 = np.percentile(times, [50, 99])
    return {"p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3)}, found


def recall(found: list[set[int]], truth: np.ndarray) -> float:
    return round(
        float(np.mean([len(f & set(t)) / len(t) for f, t in zip(found, truth, strict=True)])), 4
    )


def bytes_per_step(index: StepIndex) -> dict[str, float]:
    """The index's own memory per stored step (the features are the store's)."""
    rows = len(index)
    faiss_bytes = len(faiss.serialize_index(index._index))
    maps = index.demo_of_row.nbytes + index.step_of_row.nbytes
    sketch = sum(s.nbytes for s in index._sketch)
    return {
        "faiss_index": round(faiss_bytes / rows, 1),
        "sketch_copy": round(sketch / rows, 1),
        "row_maps": round(maps / rows, 1),
        "total": round((faiss_bytes + sketch + maps) / rows, 1),
        "features_float16_held_by_the_store": index.dim * 2,
    }


def measure_size(
    features: np.ndarray, rows: int, queries: np.ndarray, nprobes: list[int], sketches: StepIndex
) -> dict:
    demos = [features[s : min(rows, s + STEPS_PER_DEMO)] for s in range(0, rows, STEPS_PER_DEMO)]
    start = time.perf_counter()
    truth = exact_neighbours(features, rows, queries, 4)
    exact_ms = (time.perf_counter() - start) * 1e3 / len(queries)
    out: dict = {"rows": rows, "exact_full_scan_ms_per_query": round(exact_ms, 1)}
    start = time.perf_counter()
    flat = StepIndex(demos, approximate_from=rows + 1, previous=sketches)
    out["flat_sketch"] = {"build_s": round(time.perf_counter() - start, 2), **flat.describe()}
    latency, found = search_latency(flat, queries)
    out["flat_sketch"].update(latency, recall_at_4=recall(found, truth), bytes=bytes_per_step(flat))
    start = time.perf_counter()
    ivf = StepIndex(demos, approximate_from=0, previous=sketches)
    out["ivf_sketch"] = {"build_s": round(time.perf_counter() - start, 2), **ivf.describe()}
    out["ivf_sketch"]["bytes"] = bytes_per_step(ivf)
    for nprobe in nprobes:
        ivf._index.nprobe = nprobe
        latency, found = search_latency(ivf, queries)
        out["ivf_sketch"][f"nprobe_{nprobe}"] = {**latency, "recall_at_4": recall(found, truth)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--dim", type=int, default=5120)
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--nprobe", default="8,16,32,64")
    parser.add_argument("--features", type=Path, default=Path("/tmp/retrieval-scale.f16"))
    parser.add_argument("--threads", type=int, default=1, help="FAISS / BLAS threads")
    args = parser.parse_args()
    faiss.omp_set_num_threads(args.threads)
    sizes = sorted(int(s) for s in args.sizes.split(","))
    began = time.time()
    features = write_features(args.features, sizes[-1], args.dim)
    generated_s = time.time() - began
    # Project every row once; each size's indexes reuse these sketches.
    everything = [features[s : s + STEPS_PER_DEMO] for s in range(0, sizes[-1], STEPS_PER_DEMO)]
    sketches = StepIndex(everything, approximate_from=sizes[-1] + 1)
    rng = np.random.default_rng(1)
    results = []
    for rows in sizes:
        picked = np.asarray(features[np.sort(rng.integers(0, rows, args.queries))], np.float32)
        queries = picked + rng.normal(scale=0.05, size=picked.shape).astype(np.float32)
        results.append(
            measure_size(
                features, rows, queries, [int(n) for n in args.nprobe.split(",")], sketches
            )
        )
    report = {
        "dim": args.dim,
        "queries": args.queries,
        "threads": args.threads,
        "store_switches_to_ivf_at_rows": APPROXIMATE_FROM,
        "load_average_1min": os.getloadavg()[0],
        "features_generated_s": round(generated_s, 1),
        "results": results,
        "wall_s": round(time.time() - began, 1),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
