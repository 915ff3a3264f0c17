"""Does a task's success rate rise as its own successful runs become its demos?

    nice -n 10 .venv/bin/python benchmarks/promote_rounds.py --out data/promote-rounds \
        --task push-brown-box-right --task put-pink-egg-in-bowl --start-demos 5 \
        --rounds 3 --episodes 10

A `python -m server` child process (RICL_* from the environment: the shipped default
unless told otherwise) over a fresh data directory. Per task: `--start-demos` scripted
expert demos (collection seed 0) are uploaded, then each round runs `--episodes`
closed-loop episodes (`sim_client.run`'s loop, round r on seed r, so every round meets
unseen initial conditions) with every successful episode promoted to the task's demos
as it ends. Prints and writes OUT/rounds.json: per round, successes and the buffer size
it started from.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from live_server import server_process

from client.rest import RestClient
from sim_client import collect, run
from sim_client import tasks as task_lib


def one_task(url: str, task: task_lib.Task, args: argparse.Namespace) -> list[dict]:
    paths = collect.collect_task(task, args.start_demos, args.out / "demos", seed=0)
    collect.upload_task(url, task, paths, api_key=None)
    rounds = []
    with RestClient(url, timeout_s=600) as rest:
        for round_index in range(1, args.rounds + 1):
            demos_before = len(rest.list_demos(task.name))
            start = time.perf_counter()
            policy = run.connect(url, task.name, api_key=None, timeout_s=120)
            try:
                records = run.run_episodes(
                    policy,
                    task,
                    args.episodes,
                    args.out / "runs" / task.name / f"round-{round_index}",
                    seed=round_index,
                    video="none",
                    progress_bar=True,
                    promote=run.uploader(rest),
                )
            finally:
                policy.close()
            summary = run.summarise(records)
            rounds.append(
                {
                    "round": round_index,
                    "seed": round_index,
                    "demos_before": demos_before,
                    "episodes": summary["episodes"],
                    "successes": summary["successes"],
                    "waypoints": summary["waypoints"],
                    "promoted": sum(1 for r in records if r.get("promoted_demo_id")),
                    "errors": sum(1 for r in records if r.get("error")),
                    "minutes": round((time.perf_counter() - start) / 60, 1),
                }
            )
            print(json.dumps({"task": task.name, **rounds[-1]}), flush=True)
    return rounds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--task", action="append", required=True)
    parser.add_argument("--start-demos", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    env = {"RICL_DATA_DIR": str(args.out / "server-data")}
    results: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "tasks": {}}
    with server_process(env, log_path=args.out / "server.log", entry_point=True) as (url, _):
        with RestClient(url) as rest:
            results["server_info"] = rest.info()  # the policy, checkpoint, head, encoder
        for name in args.task:
            task = task_lib.get_task(name)
            results["tasks"][name] = one_task(url, task, args)
            (args.out / "rounds.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
