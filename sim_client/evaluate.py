"""Evaluate methods on held-out tasks from the same seeded initial conditions.

    python -m sim_client.evaluate --method ricl=http://127.0.0.1:8000 \
        --method base=http://127.0.0.1:8001 --method retrieve-and-play=http://127.0.0.1:8002 \
        [--tasks put-pink-egg-in-bowl ...] [--episodes 10] [--seed 1] --out docs

Each method is a running server (its own RICL_POLICY / checkpoint) that holds the
tasks and their demos (see `sim_client.collect --upload`). Episode i of task t
starts from the same initial conditions for every method (seeded by (seed, t, i)).
Writes into OUT:
  results.json   {"methods": {METHOD: {TASK: {"episodes", "successes", "waypoints"}}}}
  results.md     the table (full-task success and waypoint counts)
  results.png    stacked bars of waypoint success per task and method (as the paper)
  evaluate.json  the command line and settings
  episodes/METHOD/TASK/episode_0000.json (+ videos with --video)
`--replot` rebuilds results.md and results.png from an existing results.json.
`--merge` adds this run's cells to an existing results.json (for methods that need
one server per task, e.g. a policy finetuned on that task) instead of replacing it.
Use a seed different from the demos' collection seed (collect's default is 0).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import itertools
import json
import os
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path

from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE
from sim_client.run import (
    add_home_noise_argument,
    add_schedule_argument,
    add_trace_argument,
    connect,
    run_episodes,
    summarise,
)

Results = dict[str, dict[str, dict]]  # method -> task -> {"episodes", "successes", "waypoints"}


def parse_method(text: str) -> tuple[str, str]:
    name, sep, url = text.partition("=")
    if not sep or not name or not url:
        raise argparse.ArgumentTypeError(f"--method takes NAME=URL, got {text!r}")
    return name, url


def evaluate(
    methods: list[tuple[str, str]],
    tasks: list[task_lib.Task],
    episodes: int,
    out: Path,
    seed: int = 1,
    video: str = "none",
    max_steps: int | None = None,
    api_key: str | None = None,
    schedule: str = "chunk",
    home_noise: float = HOME_NOISE,
    trace: bool = False,
) -> Results:
    """Run every method on every task; returns the results.json cells."""
    results: Results = {}
    for name, url in methods:
        results[name] = {}
        for task in tasks:
            policy = connect(url, task.name, api_key)
            try:
                records = run_episodes(
                    policy,
                    task,
                    episodes,
                    out / "episodes" / name / task.name,
                    seed,
                    video=video,
                    max_steps=max_steps,
                    schedule=schedule,
                    home_noise=home_noise,
                    trace=trace,
                )
            finally:
                policy.close()
            results[name][task.name] = summarise(records)
            s = results[name][task.name]
            print(f"{name:20s} {task.name:36s} {s['successes']}/{s['episodes']}", file=sys.stderr)
    return results


# --- reporting ------------------------------------------------------------------------
def waypoint_order(task_name: str, cell: dict) -> list[str]:
    """The task's waypoints in order (from the suite when known)."""
    if task_name in task_lib.TASKS:
        return list(task_lib.TASKS[task_name].waypoints)
    return list(cell["waypoints"])


def stacked_fractions(cell: dict, order: list[str]) -> list[float]:
    """Bar segments, last waypoint first: each fraction reaching that waypoint but no later.

    Counts are made monotone from the end (an episode that reached a later waypoint
    counts as having reached the earlier ones), so the segments sum to at most 1.
    """
    n = max(cell["episodes"], 1)
    levels, running = [], 0.0
    for w in reversed(order):
        running = max(running, cell["waypoints"].get(w, 0) / n)
        levels.append(running)
    return [levels[0]] + [b - a for a, b in itertools.pairwise(levels)]


def markdown_table(results: Results) -> str:
    methods = list(results)
    task_names = list(dict.fromkeys(t for m in methods for t in results[m]))
    lines = [
        "| task | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for t in task_names:
        cells = []
        for m in methods:
            cell = results[m].get(t)
            if cell is None:
                cells.append("-")
                continue
            order = waypoint_order(t, cell)
            wps = "/".join(str(cell["waypoints"].get(w, 0)) for w in order)
            cells.append(f"**{cell['successes']}/{cell['episodes']}** ({wps})")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    totals = []
    for m in methods:
        k = sum(c["successes"] for c in results[m].values())
        n = sum(c["episodes"] for c in results[m].values())
        totals.append(f"**{100 * k / max(n, 1):.1f} %** ({k}/{n})")
    lines.append("| all (full-task success) | " + " | ".join(totals) + " |")
    legend = "; ".join(
        f"{t}: " + " / ".join(waypoint_order(t, results[methods[0]].get(t, {"waypoints": {}})))
        for t in task_names
    )
    return (
        "\n".join(lines)
        + "\n\nCells: full-task successes / episodes, then episodes reaching each waypoint "
        + f"in order ({legend}).\n"
    )


PLOT_COLUMNS = 6


def plot_results(results: Results, path: Path) -> Path:
    """Stacked bars: darkest = full-task success, lighter = earlier waypoints, grey = none."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(results)
    task_names = list(dict.fromkeys(t for m in methods for t in results[m]))
    columns = min(len(task_names), PLOT_COLUMNS)  # many tasks wrap onto more rows
    rows = -(-len(task_names) // columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(2.2 * columns + 1, 4.4 * rows), sharey=True, squeeze=False
    )
    for ax in axes.flat[len(task_names) :]:
        ax.set_visible(False)
    cmap = plt.get_cmap("Blues")
    for ax, t in zip(axes.flat, task_names, strict=False):
        for i, m in enumerate(methods):
            cell = results[m].get(t)
            if cell is None:
                continue
            order = waypoint_order(t, cell)
            segments = stacked_fractions(cell, order)
            bottom = 0.0
            for k, h in enumerate(segments):
                shade = cmap(0.9 - 0.6 * k / max(len(order) - 1, 1))
                label = order[len(order) - 1 - k] if i == 0 else None
                ax.bar(i, h, bottom=bottom, color=shade, edgecolor="white", label=label)
                bottom += h
            ax.bar(i, 1 - bottom, bottom=bottom, color="0.85", edgecolor="white")
        ax.set_title(t, fontsize=7)
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.4), frameon=False)
    for row in axes:
        row[0].set_ylabel("fraction of episodes")
    bottom = 0.42 / rows  # room for the legends under each row
    fig.subplots_adjust(left=0.06, right=0.99, top=1 - 0.1 / rows, bottom=bottom, wspace=0.15,
                        hspace=0.95)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def read_results(out: Path) -> Results:
    path = out / "results.json"
    return json.loads(path.read_text())["methods"] if path.is_file() else {}


def merge_results(old: Results, new: Results) -> Results:
    """``old`` with ``new``'s cells added (a cell for the same method and task is replaced)."""
    merged = {method: dict(cells) for method, cells in old.items()}
    for method, cells in new.items():
        merged.setdefault(method, {}).update(cells)
    return merged


@contextlib.contextmanager
def locked(lock_file: Path) -> Iterator[None]:
    """An exclusive flock on ``lock_file`` (created), held for the block."""
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_file, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def write_reports(results: Results, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"methods": results}, indent=2) + "\n")
    (out / "results.md").write_text(markdown_table(results))
    plot_results(results, out / "results.png")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--method",
        action="append",
        type=parse_method,
        default=[],
        metavar="NAME=URL",
        help="a method and its server (repeat)",
    )
    p.add_argument("--tasks", nargs="+", default=None, help="default: every held-out task")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--video", choices=["none", "gif", "mp4"], default="none")
    p.add_argument("--max-steps", type=int, default=None)
    add_schedule_argument(p)
    add_home_noise_argument(p)
    add_trace_argument(p)
    p.add_argument("--api-key", default=os.environ.get("RICL_API_KEY"))
    p.add_argument("--replot", action="store_true", help="only redraw from OUT/results.json")
    p.add_argument("--merge", action="store_true", help="add to OUT/results.json, keep its cells")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.replot:
        if not (results := read_results(args.out)):
            raise SystemExit(f"{args.out / 'results.json'} is missing or holds no results")
        write_reports(results, args.out)
        return 0
    if not args.method:
        raise SystemExit("give at least one --method NAME=URL")
    names = args.tasks or [t.name for t in task_lib.tasks_in_split(task_lib.HELD_OUT)]
    tasks = [task_lib.get_task(n) for n in names]
    results = evaluate(
        args.method,
        tasks,
        args.episodes,
        args.out,
        args.seed,
        args.video,
        args.max_steps,
        args.api_key,
        args.schedule,
        args.home_noise,
        args.trace,
    )
    command = "python -m sim_client.evaluate " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    config = {
        "command": command,
        "seed": args.seed,
        "episodes": args.episodes,
        "tasks": names,
        "methods": dict(args.method),
        "max_steps": args.max_steps,
        "schedule": args.schedule,
        "home_noise": args.home_noise,
    }
    with locked(args.out / ".lock"):  # several --merge runs may share OUT
        if args.merge:
            results = merge_results(read_results(args.out), results)
        write_reports(results, args.out)
        runs_path = args.out / "evaluate.json"
        runs = []
        if args.merge and runs_path.is_file():
            runs = json.loads(runs_path.read_text()).get("runs", [])
        runs_path.write_text(json.dumps({"runs": [*runs, config]}, indent=2) + "\n")
    print((args.out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
