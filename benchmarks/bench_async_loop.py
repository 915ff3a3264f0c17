"""Does the robot wait less with the asynchronous executor, and does it succeed as often?

    .venv/bin/python benchmarks/bench_async_loop.py --out data/async-loop \
        --checkpoint CKPT --policy base --head chunk --task put-red-block-in-bowl \
        --episodes 10 --seed 1 --home-noise 0.3 [--demos DIR/<task> --demo-count 20]

A `python -m server` child process serves the checkpoint (RICL_CHECKPOINT, RICL_POLICY,
RICL_ACTION_HEAD; the shipped default when --checkpoint is left out) over a fresh data
directory; the task is created (and --demos uploaded: RICL and retrieve-and-play need
them, the base does not). Then
`sim_client.run`'s loop runs the same seeded episodes twice at real-time pace (15 Hz):
synchronously (ChunkExecutor: the loop stops while each query is answered) and
asynchronously (AsyncChunkExecutor: the next chunk is asked for while the current one
runs). Prints and writes OUT/async-loop.json: per mode, successes, control steps, steps
with no action ready ("waits") and the queries' round trips.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from live_server import server_process

from client.demos import demo_paths
from client.rest import RestClient
from sim_client import run
from sim_client import tasks as task_lib

MODES = {"synchronous": False, "asynchronous": True}


def server_env(args: argparse.Namespace) -> dict[str, str]:
    env = {"RICL_DATA_DIR": str(args.out / "server-data"), "RICL_GRPC_PORT": "0"}
    if args.checkpoint:
        env["RICL_CHECKPOINT"] = str(args.checkpoint)
    if args.policy:
        env["RICL_POLICY"] = args.policy
    if args.head:
        env["RICL_ACTION_HEAD"] = args.head
    return env


def prepare_task(rest: RestClient, task: task_lib.Task, demos: Path | None, count: int) -> None:
    rest.put_task(task.name, task.prompt)
    if demos:
        rest.upload_demos(task.name, demo_paths(demos)[:count])


def one_mode(url: str, task: task_lib.Task, name: str, args: argparse.Namespace) -> dict:
    policy = run.connect(url, task.name, api_key=None, timeout_s=120)
    start = time.perf_counter()
    try:
        records = run.run_episodes(
            policy, task, args.episodes, args.out / "runs" / name, seed=args.seed,
            realtime=True, video="none", home_noise=args.home_noise, asynchronous=MODES[name],
        )  # fmt: skip
    finally:
        policy.close()
    latencies = [q for r in records for q in r["latency_ms"]]
    counts = run.waited(records)
    return {
        **run.summarise(records),
        **counts,
        "wait_share": round(counts["waits"] / max(counts["steps"], 1), 4),
        "round_trip_ms_p50": round(float(np.median(latencies)), 1) if latencies else None,
        "round_trip_ms_p99": round(float(np.percentile(latencies, 99)), 1) if latencies else None,
        "errors": sum(1 for r in records if r.get("error")),
        "minutes": round((time.perf_counter() - start) / 60, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--checkpoint", type=Path, help="default: the shipped default")
    parser.add_argument("--policy", help="RICL_POLICY (ricl, base, retrieve-and-play)")
    parser.add_argument("--head", help="RICL_ACTION_HEAD (tokens, chunk)")
    parser.add_argument("--demos", type=Path, help="a task folder of demos to upload first")
    parser.add_argument("--demo-count", type=int, default=20, help="the first N of --demos")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--home-noise", type=float, default=0.3)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    task = task_lib.get_task(args.task)
    results: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "modes": {}}
    log = args.out / "server.log"
    with server_process(server_env(args), log_path=log, entry_point=True) as (url, _):
        with RestClient(url, timeout_s=600) as rest:
            results["server_info"] = rest.info()
            prepare_task(rest, task, args.demos, args.demo_count)
        for name in MODES:
            results["modes"][name] = one_mode(url, task, name, args)
            print(json.dumps({"mode": name, **results["modes"][name]}), flush=True)
            (args.out / "async-loop.json").write_text(json.dumps(results, indent=2) + "\n")
            if results["modes"][name]["errors"]:
                raise SystemExit(f"{name}: episodes stopped on errors; see {args.out}/runs")


if __name__ == "__main__":
    main()
