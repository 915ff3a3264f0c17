"""The paper's comparison in simulation, end to end, with the project's own CLIs.

    python -m experiments.reproduce                 # every stage, in order
    python -m experiments.reproduce --stages evaluate figures

Stages (each skips work already done, so an interrupted run can be restarted):
  demos      sim_client.collect: 20 demos per priming and per held-out task (seed 0)
  features   model.train features: the image-feature cache, two processes
  train      model.train prime: the RICL-VLA and the base VLA, side by side
  calibrate  model.train calibrate: the RICL-VLA's serving lambda, on priming demos only
             (finetuned checkpoints inherit it)
  select     the candidate serving lambda (CANDIDATE_LAMBDAS) that does best closed-loop
             on two priming tasks with their own demos becomes the served one
  finetune   model.train finetune: both, on each held-out task's 20 demos
  upload     retrieval buffers, through a server's REST API with the `ricl` CLI:
             every held-out task's 20 demos; copies keeping 5 / 10 demos of one task
             (ablation); 20 random priming demos of other tasks (no-loss check); two
             priming tasks' own demos (lambda validation)
  evaluate   sim_client.evaluate over the websocket, seed 1, one server per entry of
             evaluations(): base, retrieve-and-play, RICL, the ablation, the no-loss
             check, RICL at each candidate lambda (held-out tasks), one server per
             (finetuned checkpoint, task)
  ship       the RICL checkpoint -> checkpoints/ricl-default (the server's default)
  figures    docs/results.json, docs/results/*.png, side-by-side gifs, tables.md

Work files live under data/ (gitignored); what the docs show goes to docs/.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path

import httpx

from client.rest import RestClient
from sim_client import evaluate as evaluate_cli
from sim_client import tasks as task_lib

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
ENCODER = "efficientnet-lite0@160"
DEMOS_PER_TASK = 20
COLLECT_SEED, EVAL_SEED = 0, 1
FINETUNE_EPOCHS = "3"
WORK = REPO / "data"
DEMOS = WORK / "demos"
CKPTS = WORK / "checkpoints"
SERVERS = WORK / "servers"
EVAL = WORK / "eval"
LOGS = WORK / "logs"
DOCS = REPO / "docs"
SHIPPED = REPO / "checkpoints" / "ricl-default"
ABLATION_TASK = "put-pink-egg-in-bowl"
ABLATION_DEMOS = (5, 10)  # 20 is the main run
NO_LOSS_TASKS = ("put-red-block-in-bowl", "move-green-can-right")
STAGES = (
    "demos",
    "features",
    "train",
    "calibrate",
    "select",
    "finetune",
    "upload",
    "evaluate",
    "ship",
    "figures",
)


def held_out() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.HELD_OUT)]


def priming() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.PRIMING)]


# --- processes -------------------------------------------------------------------------
def run(args: list[str], log: str) -> None:
    """Run one command to completion, output appended to data/logs/LOG.log."""
    run_side_by_side([(args, log)])


def run_side_by_side(jobs: list[tuple[list[str], str]]) -> None:
    """Run commands concurrently (one core each), output to data/logs/<log>.log; raise
    if any fails."""
    LOGS.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    processes = []
    for args, log in jobs:
        print("$", " ".join(args), "&" if len(jobs) > 1 else "", file=sys.stderr, flush=True)
        out = open(LOGS / f"{log}.log", "ab")  # noqa: SIM115 - closed below
        processes.append((subprocess.Popen(args, cwd=REPO, stdout=out, stderr=out), out, log))
    failed = []
    for process, out, log in processes:
        if process.wait() != 0:
            failed.append(log)
        out.close()
    if failed:
        raise SystemExit(f"failed: {failed}; see {LOGS}/<name>.log")
    print(f"  done in {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def server(name: str, **settings: str) -> Iterator[str]:
    """`uvicorn server.app:app` with RICL_* settings; yields its URL, stops it on exit."""
    port = free_port()
    env = {**os.environ, **{f"RICL_{k.upper()}": v for k, v in settings.items()}}
    LOGS.mkdir(parents=True, exist_ok=True)
    log = open(LOGS / f"server-{name}.log", "ab")  # noqa: SIM115 - closed below
    command = [PYTHON, "-m", "uvicorn", "server.app:app", "--port", str(port)]
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=log, stderr=log)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300
        while True:
            if process.poll() is not None:
                raise SystemExit(f"server {name} exited; see {LOGS}/server-{name}.log")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise SystemExit(f"server {name} not healthy after 300 s")
            time.sleep(0.5)
        yield url
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
        log.close()


def data_dir(name: str) -> Path:
    return SERVERS / name


def clone_data_dir(source: str, target: str) -> Path:
    """A server data dir that starts as a copy of another (hard links: the store
    never rewrites a file in place, it writes a new one and renames it)."""
    destination = data_dir(target)
    shutil.rmtree(destination, ignore_errors=True)
    shutil.copytree(data_dir(source), destination, copy_function=os.link)
    return destination


# --- stages ----------------------------------------------------------------------------
def complete_demo_dir(path: Path) -> bool:
    return len(list(path.glob("demo_*.npz"))) >= DEMOS_PER_TASK


def stage_demos() -> None:
    for split, names in (("priming", priming()), ("held-out", held_out())):
        missing = [n for n in names if not complete_demo_dir(DEMOS / split / n)]
        if missing:
            run(
                [PYTHON, "-m", "sim_client.collect", *[a for n in missing for a in ("--task", n)],
                 "--demos", str(DEMOS_PER_TASK), "--out", str(DEMOS / split),
                 "--seed", str(COLLECT_SEED), "--workers", "2"],
                f"collect-{split}",
            )  # fmt: skip


def features_command(demos: Path, shard: str) -> list[str]:
    return [PYTHON, "-m", "model.train", "features", "--demos", str(demos),
            "--encoder", ENCODER, "--shard", shard, "--threads", "1"]  # fmt: skip


def stage_features() -> None:
    for split in ("priming", "held-out"):
        run_side_by_side(
            [(features_command(DEMOS / split, f"{i}/2"), f"features-{split}-{i}") for i in (0, 1)]
        )


def trained(ckpt: Path) -> bool:
    config = ckpt / "config.json"
    if not config.is_file():
        return False
    training = json.loads(config.read_text()).get("training", {})
    return training.get("step") is not None and training.get("step") == training.get("total_steps")


def resume_flag(out: Path) -> list[str]:
    """--resume when an interrupted run left its state (model.train's OUT.train/)."""
    return ["--resume"] if out.with_name(out.name + ".train").exists() else []


def prime_command(out: Path, *extra: str) -> list[str]:
    return [PYTHON, "-m", "model.train", "prime", "--demos", str(DEMOS / "priming"),
            "--encoder", ENCODER, "--out", str(out), "--threads", "1", *extra,
            *resume_flag(out)]  # fmt: skip


def stage_train() -> None:
    jobs = []
    if not trained(CKPTS / "ricl"):
        jobs.append((prime_command(CKPTS / "ricl"), "prime-ricl"))
    if not trained(CKPTS / "base"):
        jobs.append((prime_command(CKPTS / "base", "--base"), "prime-base"))
    if jobs:
        run_side_by_side(jobs)


def serve_lambda(ckpt: Path) -> float | None:
    return json.loads((ckpt / "config.json").read_text()).get("serve_lambda")


def calibrate_command(ckpt: Path, demos: Path, *extra: str) -> list[str]:
    return [PYTHON, "-m", "model.train", "calibrate", str(ckpt), "--demos", str(demos),
            "--threads", "1", *extra]  # fmt: skip


def stage_calibrate() -> None:
    """Calibrate the primed RICL-VLA. Finetuning copies its lambda; a finetuned checkpoint
    made before calibration is given the same lambda."""
    primed = CKPTS / "ricl"
    if not trained(primed):
        raise SystemExit(f"{primed} is not a finished priming run; run the train stage")
    if serve_lambda(primed) is None:
        run(calibrate_command(primed, DEMOS / "priming"), "calibrate-ricl")
    serve_everywhere(str(serve_lambda(primed)))


def serve_everywhere(lam: str) -> None:
    """Set the primed RICL checkpoint's serving lambda and every finetuned one's to ``lam``
    (`model.train calibrate --lambdas LAM`: a grid of one value)."""
    checkpoints = [(CKPTS / "ricl", DEMOS / "priming")]
    checkpoints += [(CKPTS / "ricl-ft" / t, DEMOS / "held-out" / t) for t in held_out()]
    for ckpt, demos in checkpoints:
        if trained(ckpt) and serve_lambda(ckpt) != float(lam):
            extra = ("--lambdas", lam, "--queries", "16")
            run(calibrate_command(ckpt, demos, *extra), f"serve-lambda-{ckpt.name}")


def choose_lambda(scores: dict[str, tuple[float, float]]) -> str:
    """The key with the highest (success rate, waypoint rate); the first of equals."""
    return max(scores, key=scores.__getitem__)  # max keeps the first of equals


def stage_select() -> None:
    """Serve the RICL checkpoints with the candidate lambda that does best closed-loop on
    the priming validation tasks; the choice is written to VALIDATION/selection.json."""
    from experiments.figures import rates

    stage_evaluate(VALIDATION_EPISODES, ["validate-*"])
    results = evaluate_cli.read_results(VALIDATION)
    scores = {lam: rates(results[f"ricl-lambda{lam}"])[:2] for lam in CANDIDATE_LAMBDAS}
    best = choose_lambda(scores)
    record = {"success_and_waypoint_rate": scores, "serve_lambda": float(best)}
    (VALIDATION / "selection.json").write_text(json.dumps(record, indent=2) + "\n")
    serve_everywhere(best)


def finetune_command(kind: str, task: str) -> list[str]:
    out = CKPTS / f"{kind}-ft" / task
    return [PYTHON, "-m", "model.train", "finetune", "--task-demos", str(DEMOS / "held-out" / task),
            "--from", str(CKPTS / kind), "--out", str(out), "--epochs", FINETUNE_EPOCHS,
            "--threads", "1", *resume_flag(out)]  # fmt: skip


def stage_finetune(only: list[str] | None) -> None:
    wanted = {e.name for e in selected(only)}
    for kind in ("ricl", "base"):
        if any(w.startswith(f"{kind}-finetuned-") for w in wanted) and not trained(CKPTS / kind):
            raise SystemExit(f"{CKPTS / kind} is not a finished priming run; run the train stage")
    for task in held_out():
        jobs = [
            (finetune_command(kind, task), f"finetune-{kind}-{task}")
            for kind in ("ricl", "base")
            if f"{kind}-finetuned-{task}" in wanted and not trained(CKPTS / f"{kind}-ft" / task)
        ]
        if jobs:
            run_side_by_side(jobs)


@dataclass(frozen=True)
class Evaluation:
    """One server (policy + checkpoint + retrieval buffers) evaluated on some tasks."""

    name: str  # what --only matches (shell patterns) and the server's log name
    method: str  # its name in the results
    out: Path
    tasks: tuple[str, ...]
    buffers: str  # data/servers/<buffers>: the server's data dir starts as a copy of it
    settings: dict[str, str]
    video: str = "none"
    episodes: int | None = None  # per task; None: --episodes


MAIN, ABLATION, NO_LOSS = EVAL / "main", EVAL / "ablation", EVAL / "no-loss"
SWEEP = EVAL / "lambda-sweep"
# the main run of v1 (index-aligned copies, no length grammar), kept for comparison
BEFORE = WORK / "eval-v1" / "main"
# The serving lambdas compared closed-loop: 7, what `calibrate` chose for the shipped
# checkpoint (teacher-forced NLL on the priming demos), and 1, a lambda at which the
# layer acts (w ~ 0.5 at a typical distance). The select stage serves the one that does
# best on two priming tasks with their own demos in the buffer (VALIDATION; more
# full-task successes, ties broken by the mean waypoint rate, then the first listed):
# a choice that looks at no held-out task. SWEEP runs both on the held-out tasks.
CANDIDATE_LAMBDAS = ("7", "1")
VALIDATION = EVAL / "validation"
VALIDATION_EPISODES = 30


RETRIEVE_AND_PLAY = {"policy": "retrieve-and-play", "encoder": ENCODER}


def ricl_settings(checkpoint: Path = CKPTS / "ricl") -> dict[str, str]:
    return {"checkpoint": str(checkpoint), "policy": "ricl"}


def base_settings(checkpoint: Path = CKPTS / "base") -> dict[str, str]:
    return {"checkpoint": str(checkpoint), "policy": "base"}


def evaluations() -> list[Evaluation]:
    tasks = tuple(held_out())
    runs = [
        Evaluation("base", "base", MAIN, tasks, "tasks-only", base_settings(), "gif"),
        Evaluation(
            "retrieve-and-play", "retrieve-and-play", MAIN, tasks, "held-out", RETRIEVE_AND_PLAY
        ),
        Evaluation("ricl", "ricl", MAIN, tasks, "held-out", ricl_settings(), "gif"),
    ]  # fmt: skip
    runs += [
        Evaluation(
            f"ricl-{n}demos", f"ricl-{n}demos", ABLATION, (ABLATION_TASK,), f"held-out-{n}demos",
            ricl_settings(),
        )
        for n in ABLATION_DEMOS
    ]  # fmt: skip
    runs += [
        Evaluation("no-loss-ricl", "ricl-unrelated-demos", NO_LOSS, NO_LOSS_TASKS, "no-loss",
                   ricl_settings()),
        Evaluation("no-loss-base", "base", NO_LOSS, NO_LOSS_TASKS, "no-loss", base_settings()),
    ]  # fmt: skip
    for lam in CANDIDATE_LAMBDAS:
        settings = {**ricl_settings(), "interpolation_lambda": lam}
        runs += [
            Evaluation(f"ricl-lambda{lam}", f"ricl-lambda{lam}", SWEEP, tasks, "held-out",
                       settings),
            Evaluation(f"validate-ricl-lambda{lam}", f"ricl-lambda{lam}", VALIDATION,
                       NO_LOSS_TASKS, "priming-own", settings, episodes=VALIDATION_EPISODES),
        ]  # fmt: skip
    for kind, settings in (("ricl", ricl_settings), ("base", base_settings)):
        runs += [
            Evaluation(
                f"{kind}-finetuned-{task}", f"{kind}-finetuned", MAIN, (task,), "held-out",
                settings(CKPTS / f"{kind}-ft" / task),
            )
            for task in tasks
        ]  # fmt: skip
    return runs


def selected(only: list[str] | None) -> list[Evaluation]:
    """The evaluations named by ``only`` (shell-style patterns), or all of them."""
    return [e for e in evaluations() if not only or any(fnmatch(e.name, o) for o in only)]


def upload(url: str, task: str, directory: Path, prompt: str | None = None) -> None:
    """`ricl upload`, as a user would: creates the task, uploads the demos over REST."""
    extra = ["--prompt", prompt] if prompt else []
    run([PYTHON, "-m", "client.cli", "--server", url, "upload", "--task", task, "--no-progress",
         *extra, str(directory)], f"upload-{task}")  # fmt: skip


def server_tasks(name: str) -> dict[str, int]:
    """task id -> demo count of a stopped server's data dir (read from its files)."""
    tasks = data_dir(name) / "tasks"
    if not tasks.is_dir():
        return {}
    return {t.name: len(list((t / "demos").glob("demo-*"))) for t in tasks.iterdir() if t.is_dir()}


def unrelated_demos(task: str, count: int) -> Path:
    """``count`` priming demos of other tasks, chosen at random (seeded), as one folder."""
    rng = random.Random(f"no-loss/{task}")
    pool = sorted(p for n in priming() if n != task for p in (DEMOS / "priming" / n).glob("*.npz"))
    folder = WORK / "no-loss" / task
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    chosen = rng.sample(pool, count)
    for i, path in enumerate(chosen):
        os.link(path, folder / f"demo_{i:04d}.npz")
    (folder / "sources.json").write_text(json.dumps([str(p) for p in chosen], indent=1) + "\n")
    return folder


def build_buffers(name: str) -> None:
    """Fill data/servers/NAME through a running server's REST API (once)."""
    # two reproduce processes (e.g. two --only sets side by side) build a buffer once
    with evaluate_cli.locked(SERVERS / f".{name}.lock"):
        _build_buffers(name)


def _build_buffers(name: str) -> None:
    if name == "held-out":
        expected = dict.fromkeys(held_out(), DEMOS_PER_TASK)
    elif name == "tasks-only":  # the base VLA needs each task (its prompt), never its demos
        expected = dict.fromkeys(held_out(), 0)
    elif name in ("no-loss", "priming-own"):
        expected = dict.fromkeys(NO_LOSS_TASKS, DEMOS_PER_TASK)
    else:
        count = int(name.removeprefix("held-out-").removesuffix("demos"))
        expected = {**dict.fromkeys(held_out(), DEMOS_PER_TASK), ABLATION_TASK: count}
    if server_tasks(name) == expected:
        return
    if name.startswith("held-out-"):
        build_buffers("held-out")
        clone_data_dir("held-out", name)
    else:
        shutil.rmtree(data_dir(name), ignore_errors=True)
    # Any server with the RICL-VLA's encoder builds the same buffers (features are the
    # encoder's); the retrieve-and-play one needs no checkpoint, so this can run while
    # the RICL-VLA still trains. The RICL servers load the result from disk.
    with server(f"build-{name}", data_dir=str(data_dir(name)), **RETRIEVE_AND_PLAY) as url:
        with RestClient(url) as rest:
            if name == "tasks-only":
                for task in held_out():
                    rest.put_task(task, task_lib.get_task(task).prompt)
            elif name.startswith("held-out-"):
                demos = sorted(d["demo_id"] for d in rest.list_demos(ABLATION_TASK))
                for demo_id in demos[expected[ABLATION_TASK] :]:
                    rest.delete_demo(ABLATION_TASK, demo_id)
        if name == "held-out":
            for task in held_out():
                upload(url, task, DEMOS / "held-out" / task)
        elif name == "no-loss":
            for task in NO_LOSS_TASKS:
                prompt = task_lib.get_task(task).prompt
                upload(url, task, unrelated_demos(task, DEMOS_PER_TASK), prompt)
        elif name == "priming-own":  # priming tasks with their own (trained-on) demos
            for task in NO_LOSS_TASKS:
                upload(url, task, DEMOS / "priming" / task)


def stage_upload(only: list[str] | None) -> None:
    for name in dict.fromkeys(e.buffers for e in selected(only)):
        build_buffers(name)


def evaluate(run_: Evaluation, episodes: int, url: str) -> None:
    """sim_client.evaluate over the websocket; cells merged into OUT/results.json."""
    run([PYTHON, "-m", "sim_client.evaluate", "--method", f"{run_.method}={url}",
         "--tasks", *run_.tasks, "--episodes", str(episodes), "--seed", str(EVAL_SEED),
         "--out", str(run_.out), "--merge", "--video", run_.video],
        f"evaluate-{run_.name}")  # fmt: skip


def done(run_: Evaluation, episodes: int) -> bool:
    cells = evaluate_cli.read_results(run_.out).get(run_.method, {})
    return all(cells.get(t, {}).get("episodes") == episodes for t in run_.tasks)


def stage_evaluate(default_episodes: int, only: list[str] | None) -> None:
    for run_ in selected(only):
        episodes = run_.episodes or default_episodes
        if done(run_, episodes):
            continue
        checkpoint = run_.settings.get("checkpoint")
        if checkpoint and not trained(Path(checkpoint)):
            raise SystemExit(f"{run_.name}: {checkpoint} is not trained yet (train/finetune stage)")
        build_buffers(run_.buffers)
        name = f"eval-{run_.name}"
        clone_data_dir(run_.buffers, name)
        with server(name, data_dir=str(data_dir(name)), **run_.settings) as url:
            evaluate(run_, episodes, url)
        shutil.rmtree(data_dir(name), ignore_errors=True)


def stage_ship() -> None:
    source = CKPTS / "ricl"
    if not trained(source):
        raise SystemExit(f"{source} is not a finished training run; run the train stage")
    staging = SHIPPED.with_name(SHIPPED.name + ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging)
    shutil.rmtree(SHIPPED, ignore_errors=True)
    staging.rename(SHIPPED)


def stage_figures() -> None:
    from experiments import figures

    figures.make_all(
        main=MAIN,
        ablation=EVAL / "ablation",
        no_loss=EVAL / "no-loss",
        ablation_task=ABLATION_TASK,
        docs=DOCS,
        server_data_dir=data_dir("held-out"),
        encoder_spec=ENCODER,
        eval_seed=EVAL_SEED,
        sweep=SWEEP,
        before=BEFORE if BEFORE.is_dir() else None,
        validation=VALIDATION,
    )


RUNNERS: dict[str, Callable[[argparse.Namespace], None]] = {
    "demos": lambda _: stage_demos(),
    "features": lambda _: stage_features(),
    "train": lambda _: stage_train(),
    "calibrate": lambda _: stage_calibrate(),
    "select": lambda _: stage_select(),
    "finetune": lambda args: stage_finetune(args.only),
    "upload": lambda args: stage_upload(args.only),
    "evaluate": lambda args: stage_evaluate(args.episodes, args.only),
    "ship": lambda _: stage_ship(),
    "figures": lambda _: stage_figures(),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--episodes", type=int, default=10, help="per task and method")
    p.add_argument(
        "--only",
        nargs="+",
        help="only these evaluations (and their finetuning), shell patterns: base, "
        "retrieve-and-play, ricl, ricl-5demos, ricl-10demos, no-loss-ricl, no-loss-base, "
        "ricl-finetuned-TASK, base-finetuned-TASK ('ricl-finetuned-*')",
    )
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    for stage in args.stages:
        started = time.perf_counter()
        print(f"== {stage}", file=sys.stderr, flush=True)
        RUNNERS[stage](args)
        print(f"== {stage}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
