"""client/ stays robot-side: importing every module pulls in no torch and none of the server."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import client

FORBIDDEN = ("torch", "server", "model", "retrieval_store", "faiss", "fastapi")


def test_client_modules_import_without_torch_or_server() -> None:
    modules = sorted(f"client.{m.name}" for m in pkgutil.iter_modules(client.__path__))
    assert {"client.websocket_policy", "client.rest", "client.chunking", "client.demos"} <= set(
        modules
    )
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(bad))\n"
    )
    repo_root = Path(client.__file__).resolve().parent.parent
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=repo_root, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "", f"client/ imported {done.stdout.strip()}"
