"""Where a closed-loop episode went, against the expert from the same initial conditions.

    python -m sim_client.trace EPISODES_DIR [--home-noise 0.3] [--out DIR]

EPISODES_DIR holds episode_NNNN.json files written with `--trace` (sim_client.run or
sim_client.evaluate). For each, the scripted expert runs from the same seeded initial
conditions (task, seed, episode) and both are compared step by step: the TCP's distance
to the task's object, when each first gets within REACH_M of it, and how fast the arm
moves while it reaches (mean |joint velocity| over the first REACH_WINDOW steps). Writes
OUT/trace.json and OUT/trace.png (distance over time, policy solid, expert dashed) and
prints a table. Tells a policy that creeps (right direction, too slow) from one that
heads the wrong way or stalls.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from client import schema
from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE
from sim_client.episode import Perturbation, expert_episode
from sim_client.goals import AUX_DIM

REACH_M = 0.05  # "got to the object": the TCP within 5 cm of it
REACH_WINDOW = 30  # control steps (2 s) at the start of an episode: the reach


def expert_trace(task: task_lib.Task, seed: int, episode: int, home_noise: float) -> dict:
    """The expert's per-step TCP position, aux target and action from (task, seed, episode)."""
    tcp: list[list[float]] = []
    result = expert_episode(
        task.name, seed, episode, Perturbation(home_noise=home_noise), render=False,
        on_step=lambda env: tcp.append(env.tcp_pos().tolist()),
    )  # fmt: skip
    return {
        "tcp": tcp,
        "target": [a[:AUX_DIM].tolist() for a in result.aux],
        "action": [a.tolist() for a in result.actions],
    }


def compare(trace: dict) -> dict:
    """Distances to the object per step and the reach's summary numbers of one trace."""
    tcp = np.asarray(trace["tcp"], dtype=float)
    target = np.asarray(trace["target"], dtype=float)[:, :3]
    actions = np.asarray(trace["action"], dtype=float)
    distance = np.linalg.norm(tcp - target, axis=1)
    close = np.flatnonzero(distance < REACH_M)
    window = actions[:REACH_WINDOW, : schema.GRIPPER_INDEX]  # the joint velocities
    return {
        "distance_m": distance.round(4).tolist(),
        "start_distance_m": float(distance[0]),
        "min_distance_m": float(distance.min()),
        "first_step_within_reach": int(close[0]) if len(close) else None,
        "reach_joint_speed": float(np.abs(window).mean()) if len(window) else 0.0,
    }


def trace_episodes(episodes_dir: Path, home_noise: float) -> list[dict]:
    rows = []
    for path in sorted(episodes_dir.glob("episode_*.json")):
        record = json.loads(path.read_text())
        if "trace" not in record:
            raise SystemExit(f"{path} has no trace: run the episodes with --trace")
        task = task_lib.get_task(record["task"])
        expert = expert_trace(task, record["seed"], record["episode"], home_noise)
        rows.append(
            {
                "episode": record["episode"],
                "task": task.name,
                "success": record["success"],
                "policy": compare(record["trace"]),
                "expert": compare(expert),
            }
        )
    if not rows:
        raise SystemExit(f"no episode_*.json in {episodes_dir}")
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| episode | success | min distance policy / expert (cm) | within 5 cm at step "
        "policy / expert | reach joint speed policy / expert (rad/s) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        p, e = r["policy"], r["expert"]
        lines.append(
            f"| {r['episode']} | {'yes' if r['success'] else 'no'} | "
            f"{100 * p['min_distance_m']:.1f} / {100 * e['min_distance_m']:.1f} | "
            f"{p['first_step_within_reach']} / {e['first_step_within_reach']} | "
            f"{p['reach_joint_speed']:.3f} / {e['reach_joint_speed']:.3f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, r in enumerate(rows):
        colour = f"C{i % 10}"
        ax.plot(100 * np.asarray(r["policy"]["distance_m"]), color=colour, lw=1.2)
        ax.plot(100 * np.asarray(r["expert"]["distance_m"]), color=colour, lw=1.0, ls="--")
    ax.axhline(100 * REACH_M, color="grey", lw=0.8)
    ax.set_xlabel("control step (15 Hz)")
    ax.set_ylabel("TCP to the task's object (cm)")
    ax.set_title("policy (solid) vs expert (dashed), same initial conditions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("episodes_dir", type=Path, help="episode_NNNN.json files run with --trace")
    p.add_argument("--home-noise", type=float, default=HOME_NOISE,
                   help="the start-pose spread the episodes ran with")  # fmt: skip
    p.add_argument("--out", type=Path, help="default: EPISODES_DIR")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    rows = trace_episodes(a.episodes_dir, a.home_noise)
    out = a.out or a.episodes_dir
    out.mkdir(parents=True, exist_ok=True)
    (out / "trace.json").write_text(json.dumps(rows) + "\n")
    plot(rows, out / "trace.png")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
