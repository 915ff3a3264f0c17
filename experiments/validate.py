"""Teacher-forced validation on priming data no network trained on: each checkpoint's chunk as
served (its chunk head, mixed with the nearest neighbour's by its interpolation weight),
against the true chunk, beside retrieve-and-play's (the nearest neighbour's chunk).

    python -m experiments.validate CKPT [CKPT ...] --demos DIR [--queries 2000] [--out F.json]

DIR holds fresh demos of priming tasks (DIR/<task>/demo_*.npz, e.g. experiments.mastery's
calibration demos: seed 5, which no training demo and no evaluation uses). Each query's
neighbours come from the other demos of its task, as in training (model.data), so this is
the training loss on new initial conditions: a choice made by it (how long to train, which
head to serve) uses no held-out task. Prints the normalised chunk L1 per checkpoint and
task; the same query rows for every checkpoint.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from experiments.workdir import CACHE
from model.checkpoint import load_checkpoint
from model.data import load_demos
from model.dataset import Augment
from model.encoders import make_encoder
from model.train import layer_weight, served_chunk, served_training_set


def served_l1(ckpt_path: Path, demos_dir: Path, queries: int, seed: int) -> dict[str, dict]:
    """Per task (and "all"): mean normalised L1 of the served chunk and of replay's."""
    ckpt = load_checkpoint(ckpt_path)
    encoder = make_encoder(ckpt.meta.encoder_spec, "auto")
    demos = load_demos([demos_dir], encoder, ckpt.config.image_size, CACHE)
    data = served_training_set(demos, ckpt, seed=0)
    model = ckpt.model.eval()
    data.refresh_features(model, progress=False)
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(len(data), size=min(len(data), queries), replace=False))
    served, replay = np.zeros(len(rows)), np.zeros(len(rows))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for start in range(0, len(rows), 64):
            part = rows[start : start + 64]
            batch = data.batch(part, generator, Augment(shift=False), tokens=False)
            chunk = model.predict_chunk(batch.context).float()
            nearest = batch.context.neighbour_chunks[:, 0]
            mixed = served_chunk(model, chunk, batch, layer_weight(model, batch, ckpt.meta.d_max))
            target = batch.target_chunks
            served[start : start + len(part)] = (mixed - target).abs().mean((1, 2)).numpy()
            replay[start : start + len(part)] = (nearest - target).abs().mean((1, 2)).numpy()
    tasks = np.array([demos[d].task_id for d in data.demo_of_row[rows]])
    out = {}
    for task in [*sorted(set(tasks)), "all"]:
        chosen = tasks == task if task != "all" else np.ones(len(rows), bool)
        out[task] = {
            "queries": int(chosen.sum()),
            "served_l1": round(float(served[chosen].mean()), 4),
            "replay_l1": round(float(replay[chosen].mean()), 4),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--demos", type=Path, required=True, help="DIR/<priming task>/demo_*.npz")
    p.add_argument("--queries", type=int, default=2000, help="rows sampled, the same for all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    results = {ckpt.name: served_l1(ckpt, a.demos, a.queries, a.seed) for ckpt in a.checkpoints}
    for name, by_task in results.items():
        whole = by_task["all"]
        print(f"{name}: served {whole['served_l1']:.4f}, replay {whole['replay_l1']:.4f} "
              f"({whole['queries']} queries)")  # fmt: skip
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"demos": a.demos.name, "results": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
