"""What the experiment drivers share: the work folder's layout, child processes (commands
and servers) that stop with the driver, and whether a training run is finished.

Work files live under RICL_WORK_DIR (default data/, gitignored):
demos/, cache/, checkpoints/, servers/ (servers' data dirs), eval/, logs/.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
WORK = Path(os.environ.get("RICL_WORK_DIR", REPO / "data"))
DEMOS = WORK / "demos"
CACHE = WORK / "cache"
CKPTS = WORK / "checkpoints"
SERVERS = WORK / "servers"
EVAL = WORK / "eval"
LOGS = WORK / "logs"
DOCS = REPO / "docs"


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


# --- demos and checkpoints ---------------------------------------------------------------
def complete_demo_dir(path: Path, wanted: int) -> bool:
    return len(list(path.glob("demo_*.npz"))) >= wanted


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


def calibrations(ckpt: Path) -> list[dict]:
    """CKPT's ``model.train calibrate`` records, oldest first (none: not calibrated)."""
    config = checkpoint_config(ckpt) or {}
    return config.get("training", {}).get("calibrations", [])


def resume_flag(out: Path) -> list[str]:
    """--resume when an interrupted run left something to go on from: its optimiser state
    (model.train's OUT.train/) or a checkpoint in OUT, such as the one saved once the front
    end is trained and before the policy's first periodic checkpoint."""
    left = out.with_name(out.name + ".train").exists() or (out / "config.json").is_file()
    return ["--resume"] if left else []
