"""Speculative decoding with the retrieved neighbour as the draft: acceptance and speed-up.

    python -m benchmarks.bench_speculative --checkpoint checkpoints/ricl-t-lam1-wrist \
        --task-demos DIR/<task> [--buffer-demos 5] [--queries 100] [--drafts 0,4,8,16,88] \
        [--lambdas served,1] [--threads 1]

The real app in-process (benchmarks.bench_model_latency.served_task), the task's demos
1.. in its buffer, demo 0's steps as queries, one at a time. Every query is sent once per
draft length, in an order that rotates query by query so load drifts hit every setting
alike; the predictor's ``draft`` is switched between them (0 = plain greedy decoding,
one token per pass). Per draft length: the server's ``policy_ms`` and the decoder's own
time (``generate``), forward passes, acceptance (draft tokens kept / verified), and
whether every query decoded the same tokens as with draft 0 (it must). Drafts are
verified at every weight here (the server's RICL_SPECULATIVE_MIN_WEIGHT gate is off, or
``--min-weight``); acceptance is split by weight: at w >= 0.5 the copy always wins, so
every draft token is kept.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.bench_model_latency import infer, percentiles, served_task

COPY_WINS = 0.5  # at w >= 0.5 the interpolated argmax is the copy whatever the logits
WEIGHT_BINS = (0.0, 0.1, 0.3, 0.5, 1.01)


class DecodeRecorder:
    """Wraps the predictor's model.generate: the last call's Decoded and wall time."""

    def __init__(self, model: Any) -> None:
        self.generate = model.generate
        self.last: tuple[Any, float] | None = None
        model.generate = self

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        decoded = self.generate(*args, **kwargs)
        self.last = decoded, (time.perf_counter() - start) * 1e3
        return decoded


def measure(
    checkpoint: Path,
    task_dir: Path,
    buffer_demos: int,
    queries: int,
    warmup: int,
    drafts: list[int],
    lam: float | None,
    min_weight: float,
) -> dict:
    extra = {} if lam is None else {"interpolation_lambda": lam}
    with served_task("ricl", checkpoint, task_dir, buffer_demos, **extra) as served:
        client, task_id, stream = served
        predictor = client.app.state.ricl.policy.predictor
        predictor.draft_min_weight = min_weight
        recorder = DecodeRecorder(predictor.model)
        rows: dict[int, list[dict]] = {d: [] for d in drafts}
        for i in range(warmup + queries):
            obs = stream[i % len(stream)]
            for j in range(len(drafts)):
                draft = drafts[(i + j) % len(drafts)]
                predictor.draft = draft
                reply = infer(client, task_id, obs)
                decoded, generate_ms = recorder.last
                if i >= warmup:
                    rows[draft].append(
                        {
                            "policy_ms": reply["server_timing"]["policy_ms"],
                            "generate_ms": generate_ms,
                            "weight": reply["interpolation_weight"],
                            "tokens": decoded.tokens[0].tolist(),
                            "action_tokens": reply["action_tokens"],
                            "passes": decoded.passes,
                            "drafted": decoded.drafted,
                            "accepted": decoded.accepted,
                        }
                    )
        served_lambda = predictor.interpolation_lambda
    return summarise(rows, drafts, served_lambda)


def summarise(rows: dict[int, list[dict]], drafts: list[int], lam: float) -> dict:
    plain = rows[drafts[0]] if drafts[0] == 0 else None
    weights = np.array([r["weight"] for r in rows[drafts[0]]])
    copy_wins = weights >= COPY_WINS
    out: dict[str, Any] = {
        "lambda": lam,
        "queries": len(weights),
        "regimes": {
            "w >= 0.5 (copy always wins)": int(copy_wins.sum()),
            "w < 0.5": int((~copy_wins).sum()),
        },
        "weight_p50": round(float(np.median(weights)), 4),
        "drafts": {},
    }
    for draft in drafts:
        runs = rows[draft]
        entry: dict[str, Any] = {
            "policy_ms": percentiles([r["policy_ms"] for r in runs]),
            "generate_ms": percentiles([r["generate_ms"] for r in runs]),
            "passes_mean": round(float(np.mean([r["passes"] for r in runs])), 2),
            "action_tokens_mean": round(float(np.mean([r["action_tokens"] for r in runs])), 2),
        }
        if draft:
            entry["acceptance"] = acceptance(runs)
            for low, high in itertools.pairwise(WEIGHT_BINS):
                kept = [r for r, w in zip(runs, weights, strict=True) if low <= w < high]
                entry[f"acceptance_w_{low}-{min(high, 1.0)}"] = acceptance(kept)
        if plain is not None:
            entry["same_tokens_as_plain"] = sum(
                a["tokens"] == b["tokens"] for a, b in zip(runs, plain, strict=True)
            )
            base = out["drafts"].get(0) or entry
            entry["speedup_generate_p50"] = round(
                base["generate_ms"]["p50"] / entry["generate_ms"]["p50"], 3
            )
            entry["speedup_policy_p50"] = round(
                base["policy_ms"]["p50"] / entry["policy_ms"]["p50"], 3
            )
        out["drafts"][draft] = entry
    return out


def acceptance(runs: list[dict]) -> float | None:
    drafted = sum(r["drafted"] for r in runs)
    return round(sum(r["accepted"] for r in runs) / drafted, 3) if drafted else None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # the shipped default serves a chunk head without the interpolation layer: no tokens
    # decoded, nothing to draft; v3t is the token-decoding RICL-VLA it is trained onto
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/ricl-t-lam1-wrist"))
    parser.add_argument("--task-demos", type=Path, required=True)
    parser.add_argument("--buffer-demos", type=int, default=5, help="demos in the task")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--drafts", default="0,4,8,16,88", help="draft lengths; 0 first")
    parser.add_argument(
        "--lambdas", default="served", help="comma-separated; 'served' = the checkpoint's"
    )
    parser.add_argument("--min-weight", type=float, default=0.0, help="the server's gate")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    drafts = [int(d) for d in args.drafts.split(",")]
    lambdas = [None if v == "served" else float(v) for v in args.lambdas.split(",")]
    began = time.time()
    results = [
        measure(
            args.checkpoint,
            args.task_demos,
            args.buffer_demos,
            args.queries,
            args.warmup,
            drafts,
            lam,
            args.min_weight,
        )
        for lam in lambdas
    ]
    report = {
        "checkpoint": str(args.checkpoint),
        "task": args.task_demos.name,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        "results": results,
        "wall_s": round(time.time() - began, 1),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
