"""FAST tokenizer on real priming actions: compression and round-trip error.

    python -m benchmarks.bench_model_tokenizer --demos DIR [--held-out DIR] [--scale 10]

Every step's 15-step chunk (padded as RICL pads), quantile-normalised with the
statistics of the fitting demos; the tokenizer is fitted on the chunks of 80 %
of the demos of each task (all of them with ``--held-out DIR``) and measured on
those (fit) and on the rest, or on DIR's tasks (held out). Reads no images.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.data import ACTIONS_KEY, read_task, task_dirs
from model.fast import FastTokenizer
from model.normalize import QuantileStats
from retrieval_store.demo import action_chunk

HORIZON = 15


def chunks_of(paths: list[Path]) -> list[np.ndarray]:
    out = []
    for path in paths:
        with np.load(path, allow_pickle=False) as npz:
            actions = npz[ACTIONS_KEY].astype(np.float32)
        out.append(np.stack([action_chunk(actions, t, HORIZON) for t in range(len(actions))]))
    return out


def measure(tokenizer: FastTokenizer, stats: QuantileStats, raw: np.ndarray) -> dict:
    normed = stats.normalize(raw)
    lengths, errors, raw_errors, failures = [], [], [], 0
    for chunk in normed:
        ids = tokenizer.encode(chunk)
        decoded = tokenizer.decode(ids)
        failures += not decoded.ok
        lengths.append(len(ids))
        errors.append(np.abs(decoded.chunk - chunk).max())
        raw_errors.append(np.abs(stats.unnormalize(decoded.chunk) - stats.unnormalize(chunk)))
    lengths_arr = np.array(lengths)
    raw_err = np.stack(raw_errors)
    return {
        "chunks": len(lengths),
        "tokens_mean": float(lengths_arr.mean()),
        "tokens_p50": float(np.median(lengths_arr)),
        "tokens_p99": float(np.percentile(lengths_arr, 99)),
        "tokens_max": int(lengths_arr.max()),
        "compression_x": float(HORIZON * tokenizer.dim / lengths_arr.mean()),
        "max_abs_error_normalised": float(np.max(errors)),
        "chunk_max_abs_error_normalised_mean": float(np.mean(errors)),
        "max_abs_error_raw_per_dim": raw_err.max(axis=(0, 1)).round(4).tolist(),
        "mean_abs_error_raw": float(raw_err.mean()),
        "decode_failures": failures,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--demos", type=Path, required=True)
    parser.add_argument("--held-out", type=Path, help="measure on these tasks' demos instead")
    parser.add_argument("--scale", type=float, default=10.0)
    parser.add_argument("--vocab", type=int, default=1024)
    args = parser.parse_args()
    fit_paths, held_paths = [], []
    for task_dir in task_dirs(args.demos):
        _, _, paths = read_task(task_dir)
        cut = len(paths) if args.held_out else max(1, round(0.8 * len(paths)))
        fit_paths += paths[:cut]
        held_paths += paths[cut:]
    if args.held_out:
        held_paths = [p for d in task_dirs(args.held_out) for p in read_task(d)[2]]
    fit_chunks, held_chunks = chunks_of(fit_paths), chunks_of(held_paths)
    all_actions = np.concatenate([c[:, 0] for c in fit_chunks])
    stats = QuantileStats.fit(all_actions)
    fit_raw = np.concatenate(fit_chunks)
    tokenizer = FastTokenizer.fit(stats.normalize(fit_raw), scale=args.scale, vocab_size=args.vocab)
    report = {
        "demos": {"fit": len(fit_paths), "held_out": len(held_paths)},
        "scale": args.scale,
        "vocab_size": tokenizer.vocab_size,
        "integer_range": [tokenizer.min_value, tokenizer.max_value],
        "error_bound_normalised": tokenizer.error_bound(),
        "fit": measure(tokenizer, stats, fit_raw),
    }
    if held_chunks:
        report["held_out"] = measure(tokenizer, stats, np.concatenate(held_chunks))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
