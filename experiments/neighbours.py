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
  wrist + scene       model.encoders.WRIST_SCENE_ENCODER: the wrist embedding with 8x8
                      thumbnails of the top and side cameras

and the L1 between the two steps' normalised action chunks (the checkpoint's statistics):
what retrieve-and-play would execute against what the expert did. "same step" scores the
other demos' mean chunk at the same step index, a neighbour that knows only the time.
Where the demos have aux labels (sim_client.labels), also how far (x, y) the neighbour's
primary object is from the query's: what a copied reach would miss the object by. The
lower, the more a neighbour found this way tells the policy. Prints a table per task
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
from model.encoders import WRIST_SCENE_ENCODER, make_encoder
from model.inference import Predictor
from model.train import DEFAULT_CACHE_DIR

SAME_STEP = "same step, mean of the other demos"
TOP, WRIST = schema.CAMERAS.index("top"), schema.CAMERAS.index("wrist")


def nearest_rows(features: list[np.ndarray]) -> list[np.ndarray]:
    """Per demo i, for each of its steps, the row (in all demos' steps, in order) of the
    nearest step of another demo; ``features[i]`` (T_i, D). Found as training finds its
    neighbours (model.data.PoolRows)."""
    pool = PoolRows(features)
    return [pool.nearest_outside(i, 1)[0][:, 0] for i in range(len(features))]


def copied_error(values: list[np.ndarray], near: list[np.ndarray], norm: str) -> np.ndarray:
    """Per step of every demo, how far the nearest step's value is from its own: ``mean``
    |difference| (chunks) or the L2 ``distance`` (positions)."""
    pool = np.concatenate(values)
    errors = []
    for own, rows in zip(values, near, strict=True):
        difference = (own - pool[rows]).reshape(len(own), -1)
        errors.append(
            np.abs(difference).mean(1) if norm == "mean" else np.linalg.norm(difference, axis=1)
        )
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
    predictor: Predictor,
    demos: list[DemoRecord],
    wrist: list[DemoRecord],
    wrist_scene: list[DemoRecord],
) -> dict[str, list[np.ndarray]]:
    """``demos`` loaded with the top-camera retrieval encoder, ``wrist`` the same demos
    with it on the wrist camera, ``wrist_scene`` with WRIST_SCENE_ENCODER."""
    width = predictor.config.feature_dim  # the front end's columns, not the object cue's
    front_end = [
        predictor.encode_steps([d.images[:, c] for c in range(d.images.shape[1])], d.actions)[
            ..., :width
        ]
        for d in demos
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
        "wrist + scene": [d.retrieval for d in wrist_scene],
    }


def score(ckpt_path: Path, demos_dir: Path, encoder: str, cache_dir: Path) -> dict:
    """Per task, per feature set (and SAME_STEP): median, mean and steps."""
    ckpt = load_checkpoint(ckpt_path)
    predictor = Predictor(ckpt)
    size = ckpt.config.image_size
    demos = load_demos(demos_dir, make_encoder(encoder, "auto"), size, cache_dir)
    wrist = load_demos(demos_dir, make_encoder(f"{encoder}/wrist", "auto"), size, cache_dir)
    scene = load_demos(demos_dir, make_encoder(WRIST_SCENE_ENCODER, "auto"), size, cache_dir)
    by_task: dict[str, list[tuple[DemoRecord, DemoRecord, DemoRecord]]] = defaultdict(list)
    for versions in zip(demos, wrist, scene, strict=True):  # one demo, by each encoder
        by_task[versions[0].task_id].append(versions)
    results = {}
    for task, loaded in sorted(by_task.items()):
        task_demos, on_wrist, with_scene = (list(group) for group in zip(*loaded, strict=True))
        if len(task_demos) < 2:
            raise SystemExit(f"{task} has {len(task_demos)} demo; leaving one out needs >= 2")
        chunks = [
            ckpt.norm.actions.normalize(c) for c in step_chunks(task_demos, ckpt.meta.horizon)
        ]
        sets = feature_sets(predictor, task_demos, on_wrist, with_scene)
        near = {name: nearest_rows(features) for name, features in sets.items()}
        errors = {name: copied_error(chunks, rows, "mean") for name, rows in near.items()}
        errors[SAME_STEP] = same_step_error(chunks)
        results[task] = {
            name: {"median": float(np.median(e)), "mean": float(e.mean()), "steps": len(e)}
            for name, e in errors.items()
        }
        if all(d.aux is not None for d in task_demos):
            objects = [d.aux[:, :2] for d in task_demos]  # type: ignore[index]
            for name, rows in near.items():
                missed = copied_error(objects, rows, "distance")
                results[task][name]["object_cm_median"] = float(100 * np.median(missed))
    return results


def table(results: dict) -> str:
    names = list(next(iter(results.values())))
    rows = ["| task | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for task, figures in results.items():
        cells = [cell(figures[n]) for n in names]
        rows.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + (
        "\n\nCells: chunk L1 to the neighbour's, median / mean over steps; then, where the "
        "demos have aux labels, the median (x, y) distance from the query's object to the "
        "neighbour's.\n"
    )


def cell(figures: dict) -> str:
    text = f"{figures['median']:.3f} / {figures['mean']:.3f}"
    if "object_cm_median" in figures:
        text += f"; {figures['object_cm_median']:.1f} cm"
    return text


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
    report(table(results), results, a.out)
    return 0


def report(text: str, results: dict, out: Path | None) -> None:
    """Print the table; with ``out``, write the figures there as JSON."""
    print(text)
    if out:
        out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
