"""Which features find a neighbour worth copying? Retrieval features scored on demos.

    python -m experiments.neighbours CKPT DEMOS_DIR [--encoder efficientnet-lite0@160]
        [--cache-dir DIR] [--out FILE.json]

For every step of every demo in DEMOS_DIR, its nearest step (L2) among the other demos of
its task (leave one demo out), by each feature set:

  retrieval encoder   the frozen top-camera embedding the server retrieves by (--encoder)
  ... wrist           the same frozen encoder on the wrist camera's frames (--encoder/wrist)
  ... top + wrist     both embeddings side by side
  front end, top      the checkpoint's own learned front end, top camera only
  front end, wrist    the same front end, wrist camera only (what the policy computes anyway)
  front end, all      the same front end, every camera's features side by side

and the L1 between the two steps' normalised action chunks (the checkpoint's statistics):
what retrieve-and-play would execute against what the expert did. "same step" scores the
other demos' mean chunk at the same step index, a neighbour that knows only the time.
The lower, the more a neighbour found this way tells the policy. Prints a table per task
(median and mean over all steps); --out writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from client import schema
from model.checkpoint import load_checkpoint
from model.data import DemoRecord, PoolRows, load_demos, step_chunks
from model.encoders import make_encoder
from model.inference import Predictor
from model.train import DEFAULT_CACHE_DIR

SAME_STEP = "same step, mean of the other demos"
TOP, WRIST = schema.CAMERAS.index("top"), schema.CAMERAS.index("wrist")


def nearest_chunk_error(features: list[np.ndarray], chunks: list[np.ndarray]) -> np.ndarray:
    """Per step of every demo (in order), the mean |chunk - nearest other demo's step's
    chunk|; ``features[i]`` (T_i, D) and ``chunks[i]`` (T_i, H, A) of demo i. The nearest
    step is found as training finds its neighbours (model.data.PoolRows)."""
    pool = PoolRows(features)
    pool_chunks = np.concatenate(chunks)
    errors = []
    for i, own in enumerate(chunks):
        near, _ = pool.nearest_outside(i, 1)
        errors.append(np.abs(own - pool_chunks[near[:, 0]]).mean(axis=(1, 2)))
    return np.concatenate(errors)


def same_step_error(chunks: list[np.ndarray]) -> np.ndarray:
    """Per step, the error of the other demos' mean chunk at that step (each demo's last
    step held past its end)."""
    errors = []
    for i, own in enumerate(chunks):
        steps = np.arange(len(own))
        others = [c[np.minimum(steps, len(c) - 1)] for j, c in enumerate(chunks) if j != i]
        errors.append(np.abs(own - np.mean(others, axis=0)).mean(axis=(1, 2)))
    return np.concatenate(errors)


def feature_sets(
    predictor: Predictor, demos: list[DemoRecord], wrist: list[DemoRecord]
) -> dict[str, list[np.ndarray]]:
    """``demos`` loaded with the top-camera retrieval encoder, ``wrist`` the same demos
    with it on the wrist camera."""
    front_end = [
        predictor.encode_steps([d.images[:, c] for c in range(d.images.shape[1])]) for d in demos
    ]
    top = [d.retrieval for d in demos]
    by_wrist = [d.retrieval for d in wrist]
    return {
        "retrieval encoder": top,
        "retrieval encoder, wrist": by_wrist,
        "retrieval encoder, top + wrist": [
            np.hstack(pair) for pair in zip(top, by_wrist, strict=True)
        ],
        "front end, top": [f[:, TOP] for f in front_end],
        "front end, wrist": [f[:, WRIST] for f in front_end],
        "front end, all": [f.reshape(len(f), -1) for f in front_end],
    }


def score(ckpt_path: Path, demos_dir: Path, encoder: str, cache_dir: Path) -> dict:
    """Per task, per feature set (and SAME_STEP): median, mean and steps."""
    ckpt = load_checkpoint(ckpt_path)
    predictor = Predictor(ckpt)
    size = ckpt.config.image_size
    demos = load_demos(demos_dir, make_encoder(encoder, "auto"), size, cache_dir)
    wrist = load_demos(demos_dir, make_encoder(f"{encoder}/wrist", "auto"), size, cache_dir)
    by_task: dict[str, list[DemoRecord]] = defaultdict(list)
    wrist_by_task: dict[str, list[DemoRecord]] = defaultdict(list)
    for demo, on_wrist in zip(demos, wrist, strict=True):
        by_task[demo.task_id].append(demo)
        wrist_by_task[demo.task_id].append(on_wrist)
    results = {}
    for task, task_demos in sorted(by_task.items()):
        if len(task_demos) < 2:
            raise SystemExit(f"{task} has {len(task_demos)} demo; leaving one out needs >= 2")
        chunks = [
            ckpt.norm.actions.normalize(c) for c in step_chunks(task_demos, ckpt.meta.horizon)
        ]
        errors = {
            name: nearest_chunk_error(features, chunks)
            for name, features in feature_sets(predictor, task_demos, wrist_by_task[task]).items()
        }
        errors[SAME_STEP] = same_step_error(chunks)
        results[task] = {
            name: {"median": float(np.median(e)), "mean": float(e.mean()), "steps": len(e)}
            for name, e in errors.items()
        }
    return results


def table(results: dict) -> str:
    names = list(next(iter(results.values())))
    rows = ["| task | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for task, figures in results.items():
        cells = [f"{figures[n]['median']:.3f} / {figures[n]['mean']:.3f}" for n in names]
        rows.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n\nCells: chunk L1 to the neighbour's, median / mean over steps.\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("demos", type=Path, help="DIR/<task_id>/demo_*.npz")
    p.add_argument("--encoder", default="efficientnet-lite0@160", help="retrieval encoder spec")
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    results = score(a.checkpoint, a.demos, a.encoder, a.cache_dir)
    print(table(results))
    if a.out:
        a.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
