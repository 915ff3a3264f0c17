"""Does the RICL-VLA use its retrieved context? Teacher-forced measurements on demos.

    python -m experiments.context_use --ricl CKPT --base CKPT --demos DIR [--batches 40]
        [--out docs/results/context_use.json]

Every step of every demo under DIR is a query whose 4 neighbours come from the other
demos of its task (exactly as in training). Over a seeded sample of queries, per
condition: the mean NLL per action token and greedy token accuracy.

  base                the base VLA (no context)
  ricl                RICL-VLA, retrieved context + interpolation layer (as deployed: the
                      checkpoint's serving lambda)
  ricl, no interp.    the same network's own output, interpolation layer removed
  ricl, wrong context neighbours taken from another task's queries (the context is a
                      plausible but unrelated one), no interpolation
  1-NN tokens         the nearest neighbour's tokens as the interpolation layer offers them
                      (aligned by coefficient, model.decoding), taken as the prediction
  ricl, lambda=L      the interpolation layer with another lambda (--lambdas), same network

And, per query, how alike its chunk and its nearest neighbour's are: in normalised
actions, in FAST's quantised DCT coefficients, and in BPE tokens position by position
(what the interpolation layer mixes).

Also reported: the interpolation weight of the sampled queries (p10 / p50 / p90).
"""

from __future__ import annotations

import argparse
import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from model.batch import collate
from model.checkpoint import Checkpoint, load_checkpoint
from model.data import load_demos, step_chunks
from model.dataset import TrainingSet
from model.encoders import make_encoder
from model.inference import Predictor
from model.interpolation import interpolated_probs, interpolation_weight_torch
from model.train import DEFAULT_CACHE_DIR, training_set

BATCH = 16


def token_scores(
    probs: torch.Tensor, targets: torch.Tensor, ignore: torch.Tensor
) -> tuple[float, float, int]:
    """(summed NLL, correct greedy tokens, counted tokens) over the unignored positions."""
    safe = targets.masked_fill(ignore, 0)
    picked = probs.gather(-1, safe.unsqueeze(-1)).squeeze(-1).clamp_min(1e-9)
    keep = ~ignore
    nll = float((-picked.log() * keep).sum())
    correct = int(((probs.argmax(-1) == safe) & keep).sum())
    return nll, correct, int(keep.sum())


def wrong_context(data: TrainingSet, rng: np.random.Generator) -> TrainingSet:
    """The same queries with every row's neighbours taken from a row of another task."""
    assert data.neighbours is not None
    task_of_row = np.array([data.demos[i].task_id for i in data.demo_of_row])
    source = np.empty(len(data), dtype=np.int64)
    for task in np.unique(task_of_row):
        mine = np.flatnonzero(task_of_row == task)
        others = np.flatnonzero(task_of_row != task)
        source[mine] = rng.choice(others, size=len(mine))
    n = data.neighbours
    swapped = replace(n, demo=n.demo[source], step=n.step[source], distance=n.distance[source])
    other = copy.copy(data)  # shares the (read-only) demos, tokens and states
    other.neighbours = swapped
    return other


@torch.no_grad()
def measure(
    ckpt: Checkpoint,
    data: TrainingSet,
    rows: np.ndarray,
    interpolate: bool,
    lam: float | None = None,
) -> dict[str, float]:
    """Teacher-forced scores; ``lam`` overrides the lambda the checkpoint serves with."""
    model, cfg = ckpt.model.eval(), ckpt.config
    lam_used = Predictor(ckpt).interpolation_lambda if lam is None else lam
    totals = np.zeros(3)
    weights: list[float] = []
    for start in range(0, len(rows), BATCH):
        batch = collate([data.sample(int(r)) for r in rows[start : start + BATCH]], cfg, True)
        logits = model(batch.context)
        if interpolate and cfg.num_neighbours:
            w = interpolation_weight_torch(batch.distance, ckpt.meta.d_max, lam_used)
            probs = interpolated_probs(logits, batch.copy_tokens, w)
            weights += w.tolist()
        else:
            probs = F.softmax(logits, dim=-1)
        totals += token_scores(probs, batch.targets, batch.ignore)
    result = {"nll_per_token": totals[0] / totals[2], "token_accuracy": totals[1] / totals[2]}
    if weights:
        result["interpolation_weight_p10_p50_p90"] = np.percentile(weights, [10, 50, 90]).tolist()
    return result


def copy_baseline(ckpt: Checkpoint, data: TrainingSet, rows: np.ndarray) -> dict[str, float]:
    """Token accuracy of playing the nearest neighbour's tokens back."""
    correct = counted = 0
    for start in range(0, len(rows), BATCH):
        batch = collate(
            [data.sample(int(r)) for r in rows[start : start + BATCH]], ckpt.config, True
        )
        keep = ~batch.ignore
        correct += int(((batch.copy_tokens == batch.targets) & keep).sum())
        counted += int(keep.sum())
    return {"token_accuracy": correct / counted}


def neighbour_agreement(ckpt: Checkpoint, data: TrainingSet, rows: np.ndarray) -> dict:
    """How alike a query's chunk and its nearest neighbour's are, at three levels: the
    normalised actions, FAST's quantised DCT coefficients, and the BPE tokens."""
    assert data.neighbours is not None
    tokenizer = ckpt.tokenizer
    chunks = [ckpt.norm.actions.normalize(c) for c in step_chunks(data.demos, tokenizer.horizon)]
    action_gap, random_gap, same_coefficient, same_token = [], [], [], []
    task_of_row = np.array([data.demos[i].task_id for i in data.demo_of_row])
    rng = np.random.default_rng(0)
    for row in rows:
        demo = int(data.demo_of_row[row])
        step = int(row - data.offsets[demo])
        n_demo, n_step = int(data.neighbours.demo[row, 0]), int(data.neighbours.step[row, 0])
        query, neighbour = chunks[demo][step], chunks[n_demo][n_step]
        action_gap.append(float(np.abs(query - neighbour).mean()))
        other = int(rng.choice(np.flatnonzero(task_of_row == task_of_row[row])))
        o_demo = int(data.demo_of_row[other])
        random_step = chunks[o_demo][other - int(data.offsets[o_demo])]
        random_gap.append(float(np.abs(query - random_step).mean()))
        same_coefficient.append(
            float(np.mean(tokenizer.integers(query) == tokenizer.integers(neighbour)))
        )
        q_tokens, n_tokens = data.tokens[demo][step], data.tokens[n_demo][n_step]
        matches = sum(a == b for a, b in zip(q_tokens, n_tokens, strict=False))
        same_token.append(matches / max(len(q_tokens), len(n_tokens)))
    return {
        "mean_abs_action_gap_normalised": float(np.mean(action_gap)),
        "same_gap_to_a_random_step_of_the_task": float(np.mean(random_gap)),
        "same_dct_coefficient_fraction": float(np.mean(same_coefficient)),
        "same_bpe_token_fraction_by_position": float(np.mean(same_token)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--ricl", type=Path, required=True)
    p.add_argument("--base", type=Path, required=True)
    p.add_argument("--demos", type=Path, required=True, help="DIR/<task>/demo_*.npz")
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--lambdas", type=float, nargs="*", default=[3.0, 1.0], help="also score these lambdas"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ricl, base = load_checkpoint(args.ricl), load_checkpoint(args.base)
    demos = load_demos(args.demos, make_encoder(ricl.meta.encoder_spec), args.cache_dir)
    ricl_data, base_data = training_set(demos, ricl), training_set(demos, base)
    rng = np.random.default_rng(args.seed)
    rows = rng.choice(len(ricl_data), size=min(len(ricl_data), args.batches * BATCH), replace=False)
    results = {
        "queries": len(rows),
        "demos_dir": str(args.demos),
        "base": measure(base, base_data, rows, interpolate=False),
        "ricl": measure(ricl, ricl_data, rows, interpolate=True),
        "ricl, no interp.": measure(ricl, ricl_data, rows, interpolate=False),
        "ricl, wrong context": measure(ricl, wrong_context(ricl_data, rng), rows, False),
        "1-NN tokens": copy_baseline(ricl, ricl_data, rows),
        "query vs nearest neighbour": neighbour_agreement(ricl, ricl_data, rows),
    }
    for lam in args.lambdas:
        results[f"ricl, lambda={lam:g}"] = measure(ricl, ricl_data, rows, True, lam)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
