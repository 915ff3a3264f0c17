"""Privileged training targets for demos collected before `collect` wrote them.

    python -m sim_client.labels DIR [DIR ...] [--workers 2]

For every task folder with a collect.json, each demo's episode is replayed (physics
only: same seed, episode and noise, so the same states) and the goal's aux target
(`Goal.aux_target`: where the primary object is, where it must go) is written per
step to demo_XXXX.aux.npy (`client.demos.aux_labels_path`). The replay is checked
against the demo's recorded states; a demo that does not replay is reported and left
without labels.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client import schema
from client.demos import aux_labels_path
from sim_client.collect import exit_on_sigterm, make_pool, save_aux
from sim_client.episode import Perturbation, expert_episode


def label_demo(
    task_name: str, demo: str, seed: int, episode: int, perturbation: Perturbation
) -> str | None:
    """Replay one demo's episode; write its aux labels. Returns a problem, or None."""
    result = expert_episode(task_name, seed, episode, perturbation, render=False)
    with np.load(demo, allow_pickle=False) as npz:
        recorded = npz[schema.STATE]
    replayed = np.stack([o[schema.STATE] for o in result.observations])
    if replayed.shape != recorded.shape or not np.allclose(replayed, recorded, atol=1e-5):
        return f"{demo}: the replay of episode {episode} does not match the recorded states"
    save_aux(aux_labels_path(demo), np.stack(result.aux))
    return None


def jobs(folders: list[Path]) -> list[tuple[str, str, int, int, Perturbation]]:
    """label_demo's arguments for every demo under ``folders`` that has no labels yet."""
    found = []
    for folder in folders:
        for manifest in sorted(folder.glob("*/collect.json")):
            record = json.loads(manifest.read_text())
            perturbation = Perturbation.from_json(record)
            for demo in record["demos"]:
                path = manifest.parent / demo["file"]
                if not aux_labels_path(path).is_file():
                    job = (record["task"], str(path), record["seed"], demo["episode"], perturbation)
                    found.append(job)
    return found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="collect output folders")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    todo = jobs(args.folders)
    pool: ProcessPoolExecutor | None = make_pool(args.workers)
    problems = []
    try:
        results = (
            (label_demo(*j) for j in todo)
            if pool is None
            else (f.result() for f in [pool.submit(label_demo, *j) for j in todo])
        )
        for problem in tqdm(results, total=len(todo), desc="labels", unit="demo"):
            if problem:
                problems.append(problem)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for problem in problems:
        print(problem, file=sys.stderr)
    print(f"{len(todo) - len(problems)} demos labelled, {len(problems)} did not replay")
    return 1 if problems else 0


if __name__ == "__main__":
    exit_on_sigterm()
    raise SystemExit(main())
