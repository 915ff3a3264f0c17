"""Does the RICL-VLA use its retrieved context? Teacher-forced measurements on demos.

    python -m experiments.context_use --ricl CKPT --base CKPT --demos DIR [DIR ...]
        [--batches 20] [--lambdas 0.5 1 2 4] [--out docs/results/context_use.json]

Every step of every demo under DIR is a query whose 4 neighbours come from the other
demos of its task, exactly as in training (model.data, pools of 25). Over a seeded
sample of queries, per condition, both heads: the token head's NLL per action token and
greedy token accuracy (teacher-forced), the chunk head's L1 to the true chunk
(normalised units).

  base                  the base VLA (no context)
  ricl                  the RICL-VLA with its retrieved context, interpolation as deployed
  ricl, no interp.      the same network's own output
  ricl, unrelated       neighbours from other tasks (model.dataset.Augment), no interp.
  ricl, wrong prompt    another task's prompt, the true neighbours, no interp.
  1-NN                  the nearest neighbour's chunk / aligned tokens as the prediction
  ricl, lambda=L        (with --lambdas) the same network output interpolated at lambda L
                        instead of the checkpoint's: which serving lambda fits these demos

The lambda sweep reuses one forward pass per batch: the network's output does not depend
on lambda, only the weight it is mixed with does (a network trained at one lambda is
scored at the others as it stands, not retrained).

A network that reads its context does better with the true neighbours than with
unrelated ones; one that reads its context to find the task does well with a wrong
prompt too. On held-out demos, this is in-context learning measured without a robot.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from model.batch import Batch
from model.checkpoint import Checkpoint, load_checkpoint
from model.data import load_demos
from model.dataset import Augment, TrainingSet
from model.encoders import make_encoder
from model.inference import Predictor
from model.interpolation import (
    interpolated_chunk,
    interpolated_probs,
    interpolation_weight_torch,
)
from model.train import DEFAULT_CACHE_DIR, TrainConfig, training_set

BATCH = 16


def scores(probs: torch.Tensor, chunk: torch.Tensor, batch: Batch) -> np.ndarray:
    """(summed NLL, correct greedy tokens, counted tokens, summed chunk L1, chunks)."""
    targets, ignore = batch.targets, batch.ignore
    safe = targets.masked_fill(ignore, 0)
    picked = probs.gather(-1, safe.unsqueeze(-1)).squeeze(-1).clamp_min(1e-9)
    keep = ~ignore
    l1 = (chunk - batch.target_chunks).abs().mean(dim=(1, 2))
    return np.array(
        [
            float((-picked.log() * keep).sum()),
            int(((probs.argmax(-1) == safe) & keep).sum()),
            int(keep.sum()),
            float(l1.sum()),
            len(l1),
        ]
    )


def summary(total: np.ndarray) -> dict[str, float]:
    nll, correct, tokens, l1, chunks = total
    return {
        "nll_per_token": nll / max(tokens, 1),
        "token_accuracy": correct / max(tokens, 1),
        "chunk_l1": l1 / max(chunks, 1),
    }


def copy_probs(batch: Batch, vocab: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(batch.copy_tokens, vocab).float()


@torch.no_grad()
def measure(
    ricl: Checkpoint,
    base: Checkpoint | None,
    ricl_data: TrainingSet,
    base_data: TrainingSet | None,
    rows: np.ndarray,
    lambdas: tuple[float, ...] = (),
) -> dict[str, dict[str, float]]:
    totals: dict[str, np.ndarray] = {}
    lam = Predictor(ricl).interpolation_lambda
    vocab = ricl.config.vocab_size
    conditions = {
        "ricl": Augment(shift=False),
        "ricl, unrelated": Augment(shift=False, unrelated_neighbours=1.0),
        "ricl, wrong prompt": Augment(shift=False, wrong_prompt=1.0),
    }
    for start in range(0, len(rows), BATCH):
        chunk_rows = rows[start : start + BATCH]
        for name, augment in conditions.items():
            generator = torch.Generator().manual_seed(start)
            batch = ricl_data.batch(chunk_rows, generator, augment)
            logits, chunk = ricl.model(batch.context)
            probs = logits.softmax(-1)
            if name == "ricl":
                nearest = batch.context.neighbour_chunks[:, 0]
                for label, lam_used in (("ricl", lam), *lambda_labels(lambdas)):
                    w = interpolation_weight_torch(batch.distance, ricl.meta.d_max, lam_used)
                    mixed = interpolated_probs(logits, batch.copy_tokens, w)
                    mixed_chunk = interpolated_chunk(chunk, nearest, w)
                    add(totals, label, scores(mixed, mixed_chunk, batch))
                add(totals, "ricl, no interp.", scores(probs, chunk, batch))
                add(totals, "1-NN", scores(copy_probs(batch, vocab), nearest, batch))
            else:
                add(totals, name, scores(probs, chunk, batch))
        if base is not None and base_data is not None:
            batch = base_data.batch(chunk_rows, torch.Generator(), Augment(shift=False))
            logits, chunk = base.model(batch.context)
            add(totals, "base", scores(logits.softmax(-1), chunk, batch))
    return {name: summary(total) for name, total in totals.items()}


def lambda_labels(lambdas: tuple[float, ...]) -> list[tuple[str, float]]:
    return [(f"ricl, lambda={lam:g}", lam) for lam in lambdas]


def add(totals: dict[str, np.ndarray], name: str, values: np.ndarray) -> None:
    totals[name] = totals.get(name, np.zeros(5)) + values


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--ricl", required=True, type=Path)
    p.add_argument("--base", type=Path)
    p.add_argument("--demos", required=True, type=Path, nargs="+")
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--lambdas",
        type=float,
        nargs="*",
        default=[],
        help="also score the interpolated output at each of these lambdas",
    )
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if any(lam < 0 for lam in args.lambdas):
        p.error(f"--lambdas must be >= 0 (0: the neighbour alone), got {args.lambdas}")
    torch.set_num_threads(args.threads)
    ricl = load_checkpoint(args.ricl)
    encoder = make_encoder(ricl.meta.encoder_spec)
    demos = load_demos(args.demos, encoder, ricl.config.image_size, args.cache_dir)
    config = TrainConfig()
    ricl_data = training_set(demos, ricl, config)
    ricl_data.refresh_features(ricl.model)
    base = load_checkpoint(args.base) if args.base else None
    base_data = training_set(demos, base, config) if base else None
    rng = np.random.default_rng(args.seed)
    rows = rng.choice(len(ricl_data), size=min(len(ricl_data), BATCH * args.batches), replace=False)
    result = {
        "ricl": str(args.ricl),
        "base": str(args.base) if args.base else None,
        "demos": [str(d) for d in args.demos],
        "queries": len(rows),
        "conditions": measure(ricl, base, ricl_data, base_data, rows, tuple(args.lambdas)),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
