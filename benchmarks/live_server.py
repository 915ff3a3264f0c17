"""A real uvicorn server on loopback, in a background thread or a child process: for the
benchmarks and for the protocol-level tests (which import it from here; benchmarks never
import test modules). Not part of the installed packages."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import uvicorn
from fastapi import FastAPI

from server.app import create_app
from server.serve import uvicorn_config
from server.settings import Settings

REPO_ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextmanager
def running_server(
    settings: Settings, startup_timeout_s: float = 60.0, app: FastAPI | None = None
) -> Iterator[str]:
    """Serve ``app`` (default: create_app(settings)) on 127.0.0.1 as `python -m server` does
    (server/serve.py); yields 'http://127.0.0.1:PORT'."""
    port = free_port()
    app = app or create_app(settings, guarded_transport=True)
    config = uvicorn_config(app, settings, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + startup_timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@contextmanager
def server_process(
    env: dict[str, str],
    startup_timeout_s: float = 120.0,
    log_path: Path | None = None,
    entry_point: bool = False,
) -> Iterator[tuple[str, subprocess.Popen]]:
    """`uvicorn server.app:app` (or with `entry_point`, `python -m server`) as a child
    process (RICL_* settings in `env`).

    Yields (base URL, process). The process is killed on exit if still running.
    Its output goes to `log_path` (appended), whose tail start-up errors quote.
    """
    port = free_port()
    server = ["server"] if entry_point else ["uvicorn", "server.app:app"]
    command = [
        sys.executable,
        "-m",
        *server,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "warning",
    ]
    with open(log_path or os.devnull, "ab") as log:
        process = subprocess.Popen(
            command, env={**os.environ, **env}, cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT
        )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, process, startup_timeout_s, log_path)
        yield url, process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=30)


def wait_healthy(
    url: str, process: subprocess.Popen, timeout_s: float, log_path: Path | None = None
) -> None:
    def log_tail() -> str:
        return log_path.read_text()[-3000:] if log_path and log_path.exists() else ""

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(
                f"server exited with {process.returncode} during start-up:\n{log_tail()}"
            )
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server at {url} not healthy after {timeout_s:.0f} s:\n{log_tail()}")
