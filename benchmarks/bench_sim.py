"""Sim speed: one 15 Hz control step with three 224x224 renders, and demos/s collected.

    .venv/bin/python benchmarks/bench_sim.py [--steps 300] [--demos 6] [--workers 1 2]

Reports, for an expert episode of `put-red-block-in-bowl`: the median and p95 wall
time of env.step (33 physics steps + 3 renders), of physics alone, and of one
render; then the collection rate of `sim_client.collect` (expert + rendering +
compressed npz) with 1 and 2 worker processes, including worker start-up.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_client import collect
from sim_client import tasks as task_lib
from sim_client.episode import make_env, reset_episode
from sim_client.expert import ScriptedExpert

TASK = "put-red-block-in-bowl"


def percentiles(ms: list[float]) -> dict[str, float]:
    return {"p50_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))}


def time_steps(steps: int) -> dict[str, dict[str, float]]:
    """Wall time per control step (with and without rendering) along expert episodes."""
    task = task_lib.get_task(TASK)
    env = make_env(task, render=True)
    step_ms, physics_ms, render_ms = [], [], []
    episode = 0
    while len(step_ms) < steps:
        reset_episode(env, task, seed=0, episode=episode)
        expert = ScriptedExpert(env, task.goal.plan())
        while not expert.done and len(step_ms) < steps:
            action = expert.act()
            env.render_enabled = True
            t0 = time.perf_counter()
            env.step(action)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            env.render("top")
            render_ms.append((time.perf_counter() - t0) * 1e3)
        episode += 1
    reset_episode(env, task, seed=0, episode=0)
    expert = ScriptedExpert(env, task.goal.plan())
    env.render_enabled = False
    while not expert.done:
        action = expert.act()
        t0 = time.perf_counter()
        env.step(action)
        physics_ms.append((time.perf_counter() - t0) * 1e3)
    env.close()
    return {
        "control_step_with_3_renders": percentiles(step_ms),
        "control_step_physics_only": percentiles(physics_ms),
        "one_render_224": percentiles(render_ms),
    }


def time_collection(demos: int, workers: int) -> dict[str, float]:
    task = task_lib.get_task(TASK)
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        pool = collect.make_pool(workers)
        try:
            paths = collect.collect_task(task, demos, Path(out), seed=0, pool=pool)
        finally:
            if pool is not None:
                pool.shutdown()
        elapsed = time.perf_counter() - start
        mb = sum(p.stat().st_size for p in paths) / len(paths) / 2**20
    return {
        "workers": workers,
        "demos": demos,
        "seconds": elapsed,
        "demos_per_s": demos / elapsed,
        "mb_per_demo": mb,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--demos", type=int, default=6)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args()
    figures: dict = {"steps": time_steps(args.steps)}
    for name, s in figures["steps"].items():
        print(f"{name:30s} p50 {s['p50_ms']:6.2f} ms   p95 {s['p95_ms']:6.2f} ms")
    figures["collection"] = [time_collection(args.demos, w) for w in args.workers]
    for c in figures["collection"]:
        print(
            f"collect {c['demos']} demos, {c['workers']} worker(s): {c['seconds']:.1f} s = "
            f"{c['demos_per_s']:.2f} demos/s ({c['mb_per_demo']:.1f} MB per demo)"
        )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
