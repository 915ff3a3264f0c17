"""Scripted-expert success rate per task (physics only, no rendering).

    python -m sim_client.check_experts [--episodes 30] [--seed 0] [--tasks T ...]

Prints one line per task: successes / episodes, episode lengths, and the waypoint
counts; exits non-zero if any expert is below --min-rate.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_client import tasks as task_lib
from sim_client.episode import make_env, run_expert_episode


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--min-rate", type=float, default=0.95)
    args = p.parse_args(argv)
    chosen = [task_lib.get_task(n) for n in args.tasks] if args.tasks else list(task_lib.SUITE)
    worst = 1.0
    total_wins = total = 0
    start = time.perf_counter()
    for task in chosen:
        env = make_env(task, render=False)
        results = [
            run_expert_episode(env, task, args.seed, i, record=False) for i in range(args.episodes)
        ]
        wins = sum(r.success for r in results)
        steps = [r.steps for r in results]
        counts = {w: sum(r.waypoints[w] for r in results) for w in task.waypoints}
        worst = min(worst, wins / args.episodes)
        total_wins, total = total_wins + wins, total + args.episodes
        print(
            f"{task.split:9s} {task.name:36s} {wins:3d}/{args.episodes}  steps "
            f"{int(np.median(steps)):3d} (max {max(steps)})  {counts}"
        )
    print(f"all: {total_wins}/{total} expert successes in {time.perf_counter() - start:.0f} s")
    return 0 if worst >= args.min_rate else 1


if __name__ == "__main__":
    raise SystemExit(main())
