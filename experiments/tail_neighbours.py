"""How often a rollout retrieves the end of a demo before it has grasped anything.

    python -m experiments.tail_neighbours EVAL_DIR DEMOS_DIR [--method ricl] [--tail 10]

EVAL_DIR: sim_client.evaluate's output (episodes/METHOD/TASK/episode_*.json, written with
--trace); DEMOS_DIR/TASK: the demos that were uploaded, in upload order (demo-000001 is the
first). Per task: of the queries before the episode's first grasp, the share whose nearest
neighbour is one of its demo's last TAIL steps, where the demo has let go of the object and
lifts away or holds still. A high share means the scene before the grasp looks, to the
retrieval features, like the scene after the release, and the chunks retrieved lead away.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from client.demos import demo_paths
from client.schema import numbered_demo_id


def demo_lengths(task_demos: Path) -> dict[str, int]:
    """Stored demo id -> its step count, ids in upload order (demo-000001 first)."""
    lengths = {}
    for i, path in enumerate(demo_paths(task_demos)):
        with np.load(path, allow_pickle=False) as demo:
            lengths[numbered_demo_id(i + 1)] = len(demo["actions"])
    return lengths


def tail_share(episodes: list[dict], lengths: dict[str, int], tail: int) -> tuple[int, int]:
    """(queries before the first grasp whose nearest is in its demo's last ``tail`` steps,
    queries before the first grasp)."""
    in_tail = before = 0
    for episode in episodes:
        for query in episode["queries"]:
            if query.get("grasped"):
                break
            nearest = query.get("nearest")
            if not nearest or nearest["demo_id"] not in lengths:
                continue
            before += 1
            in_tail += nearest["step"] >= lengths[nearest["demo_id"]] - tail
    return in_tail, before


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("eval_dir", type=Path)
    p.add_argument("demos_dir", type=Path)
    p.add_argument("--method", default="ricl")
    p.add_argument("--tail", type=int, default=10, help="steps at a demo's end")
    a = p.parse_args(argv)
    folder = a.eval_dir / "episodes" / a.method
    if not folder.is_dir():
        raise SystemExit(f"{folder}: no episodes of method {a.method} (run sim_client.evaluate "
                         "with --trace)")  # fmt: skip
    print(f"| task | pre-grasp queries | nearest in a demo's last {a.tail} steps |")
    print("|---|---|---|")
    for task in sorted(p for p in folder.iterdir() if p.is_dir()):
        episodes = [json.loads(f.read_text()) for f in sorted(task.glob("episode_*.json"))]
        in_tail, before = tail_share(episodes, demo_lengths(a.demos_dir / task.name), a.tail)
        share = f"{in_tail} ({100 * in_tail / before:.0f} %)" if before else "-"
        print(f"| {task.name} | {before} | {share} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
