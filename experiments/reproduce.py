"""The paper's comparison in simulation, end to end, with the project's own CLIs (v3).

    python -m experiments.reproduce                 # every stage, in order
    python -m experiments.reproduce --stages evaluate figures
    RICL_WORK_DIR=/big/disk python -m experiments.reproduce   # work files elsewhere

Stages (each skips work already done, so an interrupted run can be restarted; training
resumes from its last periodic checkpoint):
  demos       sim_client.collect: per priming task 25 clean demos (seed 0) and 25 with
              DART-style noise on the executed joint velocities (seed 2); 20 demos per
              held-out task (seed 0), the ones a user would upload
  features    model.train features: small images + retrieval embeddings, two processes
  train-base  model.train prime --base: the base VLA (the π0-FAST analog), both heads
  gate        the base VLA closed-loop on every priming task (seed 1: initial conditions
              no demo was collected from), once per action head; the head with more
              successes (then waypoints) becomes the served one (gate/selection.json)
  train-ricl  model.train prime --init-from base: RICL priming of the base VLA, with
              wrong-prompt and unrelated-neighbour contexts (model.dataset.Augment)
  finetune    model.train finetune: both networks on each held-out task's 20 demos
  upload      retrieval buffers through a server's REST API with the `ricl` CLI: every
              held-out task's 20 demos, copies keeping 5 / 10 (ablation), 20 random
              demos of other priming tasks (no-loss check)
  evaluate    sim_client.evaluate over the websocket, seed 1, one server per entry of
              evaluations(); the same initial conditions for every method
  ship        the RICL checkpoint -> checkpoints/ricl-default (the server's default)
  figures     docs/results.json, docs/results/*.png, gifs, tables.md

Work files live under RICL_WORK_DIR (default data/, gitignored); what the docs show goes
to docs/.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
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
ENCODER = "efficientnet-lite0@160"  # retrieval (frozen); the policy reads pixels itself
HEADS = ("tokens", "chunk")
COLLECT_SEED, EVAL_SEED = 0, 1


@dataclass(frozen=True)
class DemoSet:
    name: str
    split: str
    demos: int
    seed: int
    noise: float = 0.0


PRIMING_SETS = (
    DemoSet("priming-clean", task_lib.PRIMING, 25, COLLECT_SEED),
    DemoSet("priming-noisy", task_lib.PRIMING, 25, 2, noise=0.08),
)
HELD_OUT_SET = DemoSet("held-out", task_lib.HELD_OUT, 20, COLLECT_SEED)
BASE_TRAINING = ("--epochs", "5", "--lr", "5e-4", "--warmup", "500")
RICL_TRAINING = ("--epochs", "2", "--lr", "3e-4", "--warmup", "200",
                 "--wrong-prompt", "0.3", "--unrelated-neighbours", "0.15")  # fmt: skip
FINETUNE_TRAINING = ("--epochs", "20", "--lr", "1e-4", "--warmup", "50")
GATE_EPISODES = 10

WORK = Path(os.environ.get("RICL_WORK_DIR", REPO / "data"))
DEMOS = WORK / "demos"
CACHE = WORK / "cache"
CKPTS = WORK / "checkpoints"
SERVERS = WORK / "servers"
EVAL = WORK / "eval"
LOGS = WORK / "logs"
DOCS = REPO / "docs"
SHIPPED = REPO / "checkpoints" / "ricl-default"
ABLATION_DEMOS = (5, 10)  # 20 is the main run
# one priming task per family: RICL with other tasks' demos in its buffer vs the base
NO_LOSS_TASKS = (
    "put-red-block-in-bowl",
    "put-green-can-in-tray",
    "move-orange-left",
    "move-green-can-right",
)
STAGES = (
    "demos",
    "features",
    "train-base",
    "gate",
    "train-ricl",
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


def priming_dirs() -> list[Path]:
    return [DEMOS / s.name for s in PRIMING_SETS]


# --- processes -------------------------------------------------------------------------
def run(args: list[str], log: str) -> None:
    """Run one command to completion, output appended to LOGS/LOG.log."""
    run_side_by_side([(args, log)])


def run_side_by_side(jobs: list[tuple[list[str], str]]) -> None:
    """Run commands concurrently (one core each), output to LOGS/<log>.log; raise if any
    fails."""
    LOGS.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    processes = []
    for args, log in jobs:
        print("$", " ".join(args), "&" if len(jobs) > 1 else "", file=sys.stderr, flush=True)
        out = open(LOGS / f"{log}.log", "ab")  # noqa: SIM115 - closed below
        processes.append((subprocess.Popen(args, cwd=REPO, stdout=out, stderr=out), out, log))
    failed = []
    try:
        for process, out, log in processes:
            if process.wait() != 0:
                failed.append(log)
            out.close()
    finally:  # stopped (Ctrl-C, SIGTERM): the commands stop with it, none left running
        for process, out, _ in processes:
            if process.poll() is None:
                process.terminate()
                process.wait()
            out.close()
    if failed:
        raise SystemExit(f"failed: {failed}; see {LOGS}/<name>.log")
    print(f"  done in {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)


def stop_cleanly_on_sigterm() -> None:
    """SIGTERM raises SystemExit, so the driver's servers and commands are stopped by their
    ``finally`` blocks instead of outliving it (Python's default dies without them)."""

    def stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def server(name: str, **settings: str) -> Iterator[str]:
    """`uvicorn server.app:app` with RICL_* settings; yields its URL, stops it on exit."""
    port = free_port()
    settings = {"grpc_port": "0", **settings}  # several servers at once: no shared gRPC port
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


# --- demos and features ------------------------------------------------------------------
def complete_demo_dir(path: Path, wanted: int) -> bool:
    return len(list(path.glob("demo_*.npz"))) >= wanted


def stage_demos() -> None:
    for demo_set in (*PRIMING_SETS, HELD_OUT_SET):
        names = [t.name for t in task_lib.tasks_in_split(demo_set.split)]
        out = DEMOS / demo_set.name
        missing = [n for n in names if not complete_demo_dir(out / n, demo_set.demos)]
        if missing:
            run(
                [PYTHON, "-m", "sim_client.collect", *[a for n in missing for a in ("--task", n)],
                 "--demos", str(demo_set.demos), "--out", str(out), "--seed", str(demo_set.seed),
                 "--noise", str(demo_set.noise), "--workers", "2"],
                f"collect-{demo_set.name}",
            )  # fmt: skip


def features_command(demos: list[Path], shard: str) -> list[str]:
    return [PYTHON, "-m", "model.train", "features", "--demos", *map(str, demos),
            "--encoder", ENCODER, "--cache-dir", str(CACHE), "--shard", shard,
            "--threads", "1"]  # fmt: skip


def stage_features() -> None:
    folders = [*priming_dirs(), DEMOS / HELD_OUT_SET.name]
    run_side_by_side([(features_command(folders, f"{i}/2"), f"features-{i}") for i in (0, 1)])


# --- training ----------------------------------------------------------------------------
def checkpoint_config(ckpt: Path) -> dict | None:
    """CKPT's config.json (through model.checkpoint, its one reader), or None."""
    from model.checkpoint import read_config

    return read_config(ckpt) if (ckpt / "config.json").is_file() else None


def trained(ckpt: Path) -> bool:
    config = checkpoint_config(ckpt)
    if config is None:
        return False
    training = config.get("training", {})
    return training.get("step") is not None and training.get("step") == training.get("total_steps")


def resume_flag(out: Path) -> list[str]:
    """--resume when an interrupted run left something to go on from: its optimiser state
    (model.train's OUT.train/) or a checkpoint in OUT, such as the one saved once the front
    end is trained and before the policy's first periodic checkpoint."""
    left = out.with_name(out.name + ".train").exists() or (out / "config.json").is_file()
    return ["--resume"] if left else []


def prime_command(out: Path, *extra: str) -> list[str]:
    return [PYTHON, "-m", "model.train", "prime", "--demos", *map(str, priming_dirs()),
            "--encoder", ENCODER, "--cache-dir", str(CACHE), "--out", str(out),
            "--threads", "2", *extra, *resume_flag(out)]  # fmt: skip


def stage_train_base() -> None:
    if not trained(CKPTS / "base"):
        run(prime_command(CKPTS / "base", "--base", *BASE_TRAINING), "prime-base")


def stage_train_ricl() -> None:
    base = CKPTS / "base"
    if not trained(base):
        raise SystemExit(f"{base} is not a finished training run; run the train-base stage")
    if not trained(CKPTS / "ricl"):
        run(prime_command(CKPTS / "ricl", "--init-from", str(base), *RICL_TRAINING), "prime-ricl")
    serve_everywhere(selected_head(), selected_hide_joints())


GATE_REASON = "closed-loop gate: the best success rate on the priming tasks (gate/selection.json)"


def set_serving(ckpt: Path, head: str, hide_joints: bool) -> None:
    """`model.train serve`: the head (and joints) the server serves with by default."""
    run([PYTHON, "-m", "model.train", "serve", str(ckpt), "--head", head,
         "--hide-joints", "yes" if hide_joints else "no", "--reason", GATE_REASON],
        f"serve-{ckpt.name}")  # fmt: skip


def serving(ckpt: Path) -> tuple[str | None, bool]:
    config = checkpoint_config(ckpt) or {}
    return config.get("serve_head"), bool(config.get("serve_hide_joints", False))


def serve_everywhere(head: str, hide_joints: bool) -> None:
    """Every trained checkpoint of this run serves as the gate chose."""
    checkpoints = [CKPTS / "base", CKPTS / "ricl"]
    checkpoints += [CKPTS / f"{kind}-ft" / t for kind in ("base", "ricl") for t in held_out()]
    for ckpt in checkpoints:
        if trained(ckpt) and serving(ckpt) != (head, hide_joints):
            set_serving(ckpt, head, hide_joints)


def finetune_command(kind: str, task: str) -> list[str]:
    out = CKPTS / f"{kind}-ft" / task
    return [PYTHON, "-m", "model.train", "finetune",
            "--task-demos", str(DEMOS / HELD_OUT_SET.name / task), "--from", str(CKPTS / kind),
            "--out", str(out), "--cache-dir", str(CACHE), "--threads", "1",
            *FINETUNE_TRAINING, *resume_flag(out)]  # fmt: skip


def stage_finetune(only: list[str] | None) -> None:
    wanted = {e.name for e in selected(only)}
    for kind in ("ricl", "base"):
        if any(w.startswith(f"{kind}-finetuned-") for w in wanted) and not trained(CKPTS / kind):
            raise SystemExit(f"{CKPTS / kind} is not a finished priming run")
    for task in held_out():
        jobs = [
            (finetune_command(kind, task), f"finetune-{kind}-{task}")
            for kind in ("ricl", "base")
            if f"{kind}-finetuned-{task}" in wanted and not trained(CKPTS / f"{kind}-ft" / task)
        ]
        if jobs:
            run_side_by_side(jobs)
    serve_everywhere(selected_head(), selected_hide_joints())


# --- evaluations -------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """One server (policy + checkpoint + retrieval buffers) evaluated on some tasks."""

    name: str  # what --only matches (shell patterns) and the server's log name
    method: str  # its name in the results
    out: Path
    tasks: tuple[str, ...]
    buffers: str  # SERVERS/<buffers>: the server's data dir starts as a copy of it
    settings: dict[str, str]
    video: str = "none"
    episodes: int | None = None  # per task; None: --episodes
    schedule: str | None = None  # ChunkExecutor's; None: the one the gate chose


MAIN, ABLATION, NO_LOSS, GATE = EVAL / "main", EVAL / "ablation", EVAL / "no-loss", EVAL / "gate"
RETRIEVE_AND_PLAY = {"policy": "retrieve-and-play", "encoder": ENCODER}


def ricl_settings(checkpoint: Path = CKPTS / "ricl", head: str | None = None) -> dict[str, str]:
    return {
        "checkpoint": str(checkpoint),
        "policy": "ricl",
        **({"action_head": head} if head else {}),
    }


def base_settings(
    checkpoint: Path = CKPTS / "base", head: str | None = None, hide_joints: bool = False
) -> dict[str, str]:
    return {
        "checkpoint": str(checkpoint),
        "policy": "base",
        **({"action_head": head} if head else {}),
        **({"hide_joints": "true"} if hide_joints else {}),
    }


@dataclass(frozen=True)
class Candidate:
    """A way to serve the base VLA the gate measures."""

    head: str  # "tokens" or "chunk"
    schedule: str  # ChunkExecutor's: "chunk" (RICL's) or "state"
    hide_joints: bool = False  # act with the joint positions hidden (state-dropout training)

    @property
    def key(self) -> str:
        return f"{self.head}/{self.schedule}" + ("/hidden-joints" if self.hide_joints else "")

    @property
    def method(self) -> str:
        hidden = "-hidden-joints" if self.hide_joints else ""
        schedule = f"-{self.schedule}-schedule" if self.schedule != "chunk" else ""
        return f"base-{self.head}{hidden}{schedule}"


# Each head under RICL's schedule, the chunk head under the state-based one (client.chunking)
# and with its joints hidden (the base is trained with state dropout); the best serves every
# later run. --gate-candidates picks a subset (KEY as Candidate.key).
GATE_CANDIDATES = (
    Candidate("tokens", "chunk"),
    Candidate("chunk", "chunk"),
    Candidate("chunk", "state"),
    Candidate("chunk", "chunk", hide_joints=True),
)


def gate_candidates(keys: list[str] | None = None) -> tuple[Candidate, ...]:
    chosen = tuple(c for c in GATE_CANDIDATES if keys is None or c.key in keys)
    if not chosen:
        raise SystemExit(f"no gate candidate {keys}; known: {[c.key for c in GATE_CANDIDATES]}")
    return chosen


def gate_evaluations(keys: list[str] | None = None) -> list[Evaluation]:
    return [
        Evaluation(f"gate-{c.method}", c.method, GATE, tuple(priming()), "priming-tasks-only",
                   base_settings(head=c.head, hide_joints=c.hide_joints),
                   episodes=GATE_EPISODES, schedule=c.schedule)
        for c in gate_candidates(keys)
    ]  # fmt: skip


def evaluations() -> list[Evaluation]:
    tasks = tuple(held_out())
    runs = [
        *gate_evaluations(),
        Evaluation("base", "base", MAIN, tasks, "tasks-only", base_settings(), "gif"),
        Evaluation(
            "retrieve-and-play", "retrieve-and-play", MAIN, tasks, "held-out", RETRIEVE_AND_PLAY
        ),
        Evaluation("ricl", "ricl", MAIN, tasks, "held-out", ricl_settings(), "gif"),
    ]  # fmt: skip
    runs += [  # the head not served by default, for the record
        Evaluation(f"ricl-{head}", f"ricl-{head}-head", MAIN, tasks, "held-out",
                   ricl_settings(head=head))
        for head in other_heads()
    ]  # fmt: skip
    runs += [
        Evaluation(f"ricl-{n}demos", f"ricl-{n}demos", ABLATION, tasks, f"held-out-{n}demos",
                   ricl_settings())
        for n in ABLATION_DEMOS
    ]  # fmt: skip
    runs.append(
        Evaluation("no-loss-ricl", "ricl-unrelated-demos", NO_LOSS, NO_LOSS_TASKS, "no-loss",
                   ricl_settings())
    )  # fmt: skip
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
    """The evaluations named by ``only`` (shell-style patterns), or all but the gate's."""
    if not only:
        return [e for e in evaluations() if e.out != GATE]
    return [e for e in evaluations() if any(fnmatch(e.name, o) for o in only)]


def choose(scores: dict[str, tuple[float, float]]) -> str:
    """The key with the highest (success rate, waypoint rate); the first of equals."""
    return max(scores, key=scores.__getitem__)  # max keeps the first of equals


def selection() -> dict:
    record = GATE / "selection.json"
    if not record.is_file():
        raise SystemExit(f"no {record}: run the gate stage first")
    return json.loads(record.read_text())


def selected_head() -> str:
    """The head the gate chose (gate/selection.json)."""
    return selection()["serve_head"]


def selected_schedule() -> str:
    return selection()["schedule"]


def selected_hide_joints() -> bool:
    return bool(selection().get("hide_joints", False))


def other_heads() -> tuple[str, ...]:
    """The heads the gate did not choose (all of them before it has run)."""
    if not (GATE / "selection.json").is_file():
        return HEADS
    return tuple(h for h in HEADS if h != selected_head())


def stage_gate(episodes: int, keys: list[str] | None = None) -> None:
    """The base VLA on every priming task in each candidate way; the best is served."""
    from experiments.figures import rates

    candidates = gate_candidates(keys)
    stage_evaluate(episodes, [e.name for e in gate_evaluations(keys)])
    results = evaluate_cli.read_results(GATE)
    scores = {c.key: rates(results[c.method])[:2] for c in candidates}
    best = next(c for c in candidates if c.key == choose(scores))
    record = {
        "success_and_waypoint_rate": scores,
        "serve_head": best.head,
        "schedule": best.schedule,
        "hide_joints": best.hide_joints,
        "method": best.method,
    }
    (GATE / "selection.json").write_text(json.dumps(record, indent=2) + "\n")
    serve_everywhere(best.head, best.hide_joints)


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
    """``count`` priming demos (clean) of other tasks, chosen at random (seeded), as one folder."""
    rng = random.Random(f"no-loss/{task}")
    clean = DEMOS / PRIMING_SETS[0].name
    pool = sorted(p for n in priming() if n != task for p in (clean / n).glob("*.npz"))
    folder = WORK / "no-loss" / task
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    chosen = rng.sample(pool, count)
    for i, path in enumerate(chosen):
        os.link(path, folder / f"demo_{i:04d}.npz")
    (folder / "sources.json").write_text(json.dumps([str(p) for p in chosen], indent=1) + "\n")
    return folder


def expected_buffers(name: str) -> dict[str, int]:
    """task id -> demo count the buffer NAME holds once built."""
    demos = HELD_OUT_SET.demos
    if name == "held-out":
        return dict.fromkeys(held_out(), demos)
    if name == "tasks-only":  # the base VLA needs each task (its prompt), never its demos
        return dict.fromkeys(held_out(), 0)
    if name == "priming-tasks-only":
        return dict.fromkeys(priming(), 0)
    if name == "no-loss":
        return dict.fromkeys(NO_LOSS_TASKS, demos)
    count = int(name.removeprefix("held-out-").removesuffix("demos"))
    return dict.fromkeys(held_out(), count)


def build_buffers(name: str) -> None:
    """Fill SERVERS/NAME through a running server's REST API (once)."""
    # two reproduce processes (e.g. two --only sets side by side) build a buffer once
    with evaluate_cli.locked(SERVERS / f".{name}.lock"):
        _build_buffers(name)


def _build_buffers(name: str) -> None:
    expected = expected_buffers(name)
    if server_tasks(name) == expected:
        return
    if name.startswith("held-out-"):
        build_buffers("held-out")
        clone_data_dir("held-out", name)
    else:
        shutil.rmtree(data_dir(name), ignore_errors=True)
    # The store's retrieval features are the encoder's alone; each RICL server adds its
    # checkpoint's front-end features when it loads the buffer. A retrieve-and-play
    # server needs no checkpoint, so buffers can be built while the networks train.
    with server(f"build-{name}", data_dir=str(data_dir(name)), **RETRIEVE_AND_PLAY) as url:
        with RestClient(url) as rest:
            if name.endswith("tasks-only"):
                for task in expected:
                    rest.put_task(task, task_lib.get_task(task).prompt)
            elif name.startswith("held-out-"):
                for task, keep in expected.items():
                    demos = sorted(d["demo_id"] for d in rest.list_demos(task))
                    for demo_id in demos[keep:]:
                        rest.delete_demo(task, demo_id)
        if name == "held-out":
            for task in held_out():
                upload(url, task, DEMOS / HELD_OUT_SET.name / task)
        elif name == "no-loss":
            for task in NO_LOSS_TASKS:
                prompt = task_lib.get_task(task).prompt
                upload(url, task, unrelated_demos(task, HELD_OUT_SET.demos), prompt)


def stage_upload(only: list[str] | None) -> None:
    for name in dict.fromkeys(e.buffers for e in selected(only)):
        build_buffers(name)


def evaluate(run_: Evaluation, episodes: int, url: str) -> None:
    """sim_client.evaluate over the websocket; cells merged into OUT/results.json."""
    schedule = run_.schedule or selected_schedule()
    run([PYTHON, "-m", "sim_client.evaluate", "--method", f"{run_.method}={url}",
         "--tasks", *run_.tasks, "--episodes", str(episodes), "--seed", str(EVAL_SEED),
         "--out", str(run_.out), "--merge", "--video", run_.video, "--schedule", schedule],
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
            raise SystemExit(f"{run_.name}: {checkpoint} is not trained yet (a training stage)")
        build_buffers(run_.buffers)
        name = f"eval-{run_.name}"
        clone_data_dir(run_.buffers, name)
        with server(name, data_dir=str(data_dir(name)), **run_.settings) as url:
            evaluate(run_, episodes, url)
        shutil.rmtree(data_dir(name), ignore_errors=True)


def stage_ship() -> None:
    source = CKPTS / "ricl"
    if not trained(source):
        raise SystemExit(f"{source} is not a finished training run; run the train-ricl stage")
    staging = SHIPPED.with_name(SHIPPED.name + ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging)
    shutil.rmtree(SHIPPED, ignore_errors=True)
    staging.rename(SHIPPED)


def stage_figures() -> None:
    from experiments import figures

    figures.make_all(
        main=MAIN,
        ablation=ABLATION,
        no_loss=NO_LOSS,
        gate=GATE,
        docs=DOCS,
        server_data_dir=data_dir("held-out"),
        encoder_spec=ENCODER,
        eval_seed=EVAL_SEED,
        no_loss_tasks=NO_LOSS_TASKS,
    )


RUNNERS: dict[str, Callable[[argparse.Namespace], None]] = {
    "demos": lambda _: stage_demos(),
    "features": lambda _: stage_features(),
    "train-base": lambda _: stage_train_base(),
    "gate": lambda args: stage_gate(args.episodes, args.gate_candidates),
    "train-ricl": lambda _: stage_train_ricl(),
    "finetune": lambda args: stage_finetune(args.only),
    "upload": lambda args: stage_upload(args.only),
    "evaluate": lambda args: stage_evaluate(args.episodes, args.only),
    "ship": lambda _: stage_ship(),
    "figures": lambda _: stage_figures(),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--episodes", type=int, default=20, help="per task and method")
    p.add_argument(
        "--only",
        nargs="+",
        help="only these evaluations (and their finetuning), shell patterns: base, "
        "retrieve-and-play, ricl, ricl-tokens, ricl-chunk, ricl-5demos, ricl-10demos, "
        "no-loss-ricl, ricl-finetuned-TASK, base-finetuned-TASK ('ricl-finetuned-*'), "
        "gate-base-HEAD[-hidden-joints][-state-schedule]",
    )
    keys = [c.key for c in GATE_CANDIDATES]
    p.add_argument("--gate-candidates", nargs="+", metavar="KEY",
                   help=f"the gate measures only these: {keys}")  # fmt: skip
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    for stage in args.stages:
        started = time.perf_counter()
        print(f"== {stage}", file=sys.stderr, flush=True)
        RUNNERS[stage](args)
        print(f"== {stage}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    stop_cleanly_on_sigterm()
    raise SystemExit(main())
