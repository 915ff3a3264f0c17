"""One expert demo per task family as a gif (top | side | wrist), for docs/sim/.

    python -m sim_client.make_gifs --out docs/sim [--seed 0] [--stride 2]

A strip under each frame has one cell per waypoint of the task, green once reached.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sim_client import tasks as task_lib
from sim_client.episode import make_env, reset_episode
from sim_client.expert import ScriptedExpert
from sim_client.video import tile, with_status, write_video


def one_task_per_family() -> list[task_lib.Task]:
    seen: dict[str, task_lib.Task] = {}
    for task in task_lib.SUITE:
        seen.setdefault(task.family, task)
    return list(seen.values())


def expert_frames(task: task_lib.Task, seed: int, episode: int, stride: int) -> tuple[list, bool]:
    """Frames of one expert episode (every `stride`-th step, and the last)."""
    env = make_env(task, render=True)
    obs, progress = reset_episode(env, task, seed, episode)
    expert = ScriptedExpert(env, task.goal.plan())
    frames = []
    while env.steps < task.max_steps and not expert.done:
        if env.steps % stride == 0:
            frames.append(with_status(tile(obs), list(progress.reached.values())))
        obs = env.step(expert.act())
        progress.update(env)
    frames.append(with_status(tile(obs), list(progress.reached.values())))
    frames += [frames[-1]] * 8  # hold the last frame
    env.close()
    return frames, progress.success


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs/sim"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--stride", type=int, default=2, help="keep every n-th control step")
    p.add_argument("--scale", type=float, default=0.5, help="downscale factor of the frames")
    args = p.parse_args(argv)
    index = []
    for task in one_task_per_family():
        frames, success = expert_frames(task, args.seed, args.episode, args.stride)
        step = round(1 / args.scale)
        frames = [np.ascontiguousarray(f[::step, ::step]) for f in frames]
        path = write_video(args.out / f"{task.family}.gif", frames, fps=15 / args.stride)
        index.append(
            {
                "family": task.family,
                "task": task.name,
                "prompt": task.prompt,
                "gif": path.name,
                "success": success,
                "waypoints": list(task.waypoints),
            }
        )
        print(f"{path}  {task.name}  success={success}")
    (args.out / "gifs.json").write_text(json.dumps(index, indent=2) + "\n")
    (args.out / "README.md").write_text(gallery(index))
    return 0


def gallery(index: list[dict]) -> str:
    """docs/sim/README.md: the gifs with their tasks, prompts and waypoints."""
    lines = [
        "# Scripted expert demos, one per task family",
        "",
        "Made with `python -m sim_client.make_gifs --out docs/sim` (seed 0, episode 0; every 2nd",
        "control step at half resolution). Left to right: top (exterior), side, wrist camera.",
        "The strip under the frames has one cell per waypoint, green once reached.",
        "",
    ]
    for e in index:
        lines += [
            f"## {e['family']}: `{e['task']}`",
            "",
            f'"{e["prompt"]}" — waypoints: ' + " → ".join(e["waypoints"]),
            "",
            f"![{e['task']}]({e['gif']})",
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
