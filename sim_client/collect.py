"""Collect scripted-expert demos in the server's upload format, optionally uploading them.

    python -m sim_client.collect --task put-red-block-in-bowl --demos 20 --out demos \
        [--seed 0] [--workers 2] [--upload http://127.0.0.1:8000 [--api-key KEY]]

Writes OUT/<task>/task.json and OUT/<task>/demo_0000.npz ... (np.savez_compressed;
keys of client/schema.py). Only successful expert episodes become demos: episode
indices 0, 1, 2, ... of the seed are tried in order and failures are skipped, so a
command line always gives the same demos. `--task` may be repeated, or be
`priming`, `held-out` or `all`. With `--upload`, each task is created on the server
(its prompt and description) and its demos uploaded.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.demos import aux_labels_path, demo_paths, save_demo, write_task_file
from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE
from sim_client.episode import CLEAN, Perturbation, expert_episode

MAX_ATTEMPTS_FACTOR = 2  # try at most this many episodes per wanted demo
STAGING_PREFIX = ".episode_"


@dataclass(frozen=True)
class EpisodeOutcome:
    episode: int
    success: bool
    steps: int
    path: str | None  # staged demo file when successful
    seconds: float


def _collect_episode(
    task_name: str, seed: int, episode: int, out_dir: str, perturbation: Perturbation
) -> EpisodeOutcome:
    """Worker: run one expert episode and stage its demo file if it succeeded."""
    start = time.perf_counter()
    result = expert_episode(task_name, seed, episode, perturbation, render=True)
    path = None
    if result.success:
        staged = Path(out_dir) / f"{STAGING_PREFIX}{episode:05d}.npz"
        path = str(save_demo(staged, result.demo()))
        save_aux(aux_labels_path(staged), np.stack(result.aux))
    return EpisodeOutcome(episode, result.success, result.steps, path, time.perf_counter() - start)


def save_aux(path: Path, aux: np.ndarray) -> None:
    temporary = path.with_name(f".{path.name}.tmp.npy")
    np.save(temporary, aux.astype(np.float32), allow_pickle=False)
    os.replace(temporary, path)


def _remove_old_demos(task_dir: Path) -> None:
    staged = task_dir.glob(f"{STAGING_PREFIX}*.npz")
    for old in [*demo_paths(task_dir), *staged]:
        old.unlink()
        aux_labels_path(old).unlink(missing_ok=True)


def make_pool(workers: int) -> ProcessPoolExecutor | None:
    """Worker processes (spawned: EGL contexts do not survive a fork); None = in-process."""
    if workers <= 1:
        return None
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def collect_task(
    task: task_lib.Task,
    demos: int,
    out: Path,
    seed: int = 0,
    pool: ProcessPoolExecutor | None = None,
    perturbation: Perturbation = CLEAN,
) -> list[Path]:
    """Collect `demos` successful expert demos of `task` into OUT/<task>/.

    ``perturbation.action_noise`` > 0: the arm executes the expert's joint velocities plus
    correlated noise of that std (rad/s, DART-style) while the demo records the expert's
    own actions; ``home_noise``: the spread (rad per joint) of the arm's start pose around
    home; ``miss_rate``: the share of episodes that begin with a staged missed grasp
    (episode.run_expert_episode)."""
    task_dir = out / task.name
    task_dir.mkdir(parents=True, exist_ok=True)
    _remove_old_demos(task_dir)
    write_task_file(task_dir, task.name, task.prompt, task.description or None)
    outcomes: list[EpisodeOutcome] = []
    next_episode = 0
    bar = tqdm(total=demos, desc=task.name, unit="demo", file=sys.stderr)
    try:
        while sum(o.success for o in outcomes) < demos:
            missing = demos - sum(o.success for o in outcomes)
            if next_episode + missing > demos * MAX_ATTEMPTS_FACTOR:
                raise RuntimeError(f"{task.name}: the expert failed too often ({outcomes})")
            batch = range(next_episode, next_episode + missing)
            next_episode += missing
            args = [(task.name, seed, i, str(task_dir), perturbation) for i in batch]
            if pool is None:
                results = (_collect_episode(*a) for a in args)
            else:
                results = (f.result() for f in [pool.submit(_collect_episode, *a) for a in args])
            for outcome in results:
                outcomes.append(outcome)
                bar.update(int(outcome.success))
    finally:
        bar.close()
    kept = sorted((o for o in outcomes if o.success), key=lambda o: o.episode)[:demos]
    paths = []
    for k, outcome in enumerate(kept):
        final = task_dir / f"demo_{k:04d}.npz"
        os.replace(aux_labels_path(outcome.path), aux_labels_path(final))  # type: ignore[arg-type]
        os.replace(outcome.path, final)  # type: ignore[arg-type]
        paths.append(final)
    for extra in task_dir.glob(f"{STAGING_PREFIX}*.npz"):
        extra.unlink()
        aux_labels_path(extra).unlink(missing_ok=True)
    _write_manifest(task_dir, task, seed, outcomes, kept, perturbation)
    return paths


def _write_manifest(
    task_dir: Path,
    task,
    seed: int,
    outcomes,
    kept,
    perturbation: Perturbation,
) -> None:
    """collect.json: how the demos were made (seed, episode indices, expert failures)."""
    manifest = {
        "task": task.name,
        "seed": seed,
        **perturbation.to_json(),
        "demos": [
            {"file": f"demo_{k:04d}.npz", "episode": o.episode, "steps": o.steps}
            for k, o in enumerate(kept)
        ],
        "expert_failures": sorted(o.episode for o in outcomes if not o.success),
        "seconds_per_episode": round(sum(o.seconds for o in outcomes) / len(outcomes), 3),
    }
    (task_dir / "collect.json").write_text(json.dumps(manifest, indent=2) + "\n")


def upload_task(url: str, task: task_lib.Task, paths: list[Path], api_key: str | None) -> None:
    """Create the task on the server (prompt, description) and upload its demos."""
    from client.rest import RestClient

    with RestClient(url, api_key=api_key) as rest:
        rest.put_task(task.name, task.prompt, task.description or None)
        rest.upload_demos(task.name, paths, progress=True)


def resolve_tasks(names: list[str]) -> list[task_lib.Task]:
    """Task names, or the split names `priming`, `held-out`, `all`."""
    chosen: list[task_lib.Task] = []
    for name in names:
        if name == "all":
            chosen += list(task_lib.SUITE)
        elif name in (task_lib.PRIMING, task_lib.HELD_OUT):
            chosen += task_lib.tasks_in_split(name)
        else:
            chosen.append(task_lib.get_task(name))
    unique = {t.name: t for t in chosen}
    return list(unique.values())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", action="append", required=True, help="task name, split or 'all'")
    p.add_argument("--demos", type=int, default=20, help="successful demos per task")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="std (rad/s) of correlated noise added to the executed joint velocities; "
        "the demos keep the expert's actions (DART-style recovery data)",
    )
    p.add_argument(
        "--home-noise",
        type=float,
        default=HOME_NOISE,
        help="spread (rad, uniform per joint) of the arm's start pose around home; wide "
        "spreads stop the start joints from telling a policy where the reach goes",
    )
    p.add_argument(
        "--miss-rate",
        type=float,
        default=0.0,
        help="share of episodes that begin with a staged missed grasp (the arm closes "
        "beside the object) while the demo records the expert's recovery",
    )
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--upload", metavar="URL", help="server base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", default=os.environ.get("RICL_API_KEY"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.demos < 1:
        raise SystemExit("--demos must be >= 1")
    start = time.perf_counter()
    total = 0
    pool = make_pool(args.workers)
    try:
        for task in resolve_tasks(args.task):
            paths = collect_task(
                task,
                args.demos,
                args.out,
                seed=args.seed,
                pool=pool,
                perturbation=Perturbation(args.noise, args.home_noise, args.miss_rate),
            )
            total += len(paths)
            if args.upload:
                upload_task(args.upload, task, paths, args.api_key)
    finally:  # stopped too: queued episodes dropped, the running ones end, workers exit
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    elapsed = time.perf_counter() - start
    print(f"{total} demos in {elapsed:.1f} s ({total / elapsed:.2f} demos/s) -> {args.out}")
    return 0


def exit_on_sigterm() -> None:
    """SIGTERM (a driver stopping its commands) raises SystemExit, so ``finally`` blocks run:
    here main's shuts the worker pool down, in experiments' drivers they stop the servers and
    commands started; by default the process dies and what it started lives on."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


if __name__ == "__main__":
    exit_on_sigterm()
    raise SystemExit(main())
