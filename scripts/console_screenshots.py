"""The console's screenshots in docs/console/, from a real server and real sim demos.

    .venv/bin/python scripts/console_screenshots.py [--out docs/console] [--task NAME]

Collects 5 expert demos of a sim task, starts the shipped default policy on loopback with a
fresh data directory, uploads 4 of the demos, sends the 5th demo's frames as a robot's
queries (so the neighbours are near, not identical), and photographs the tasks, task, live
and server views in headless Chromium (Debian's, as the browser tests use).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from playwright.sync_api import expect, sync_playwright

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO_ROOT), str(REPO_ROOT / "benchmarks")]

from live_server import running_server  # noqa: E402

from client import schema  # noqa: E402
from client.rest import RestClient  # noqa: E402
from client.websocket_policy import WebsocketPolicy  # noqa: E402
from server.settings import Settings  # noqa: E402

QUERY_STEPS = range(10, 70, 6)


def collect(task: str, out: Path) -> list[Path]:
    command = [sys.executable, "-m", "sim_client.collect", "--task", task, "--demos", "5"]
    subprocess.run([*command, "--out", str(out), "--workers", "1"], check=True, cwd=REPO_ROOT)
    return sorted((out / task).glob("demo_*.npz"))


def query(url: str, task: str, demo: Path) -> None:
    with np.load(demo, allow_pickle=False) as npz:
        frames = {key: npz[key] for key in (*schema.IMAGE_KEYS, schema.STATE)}
    with WebsocketPolicy(f"{url.replace('http', 'ws')}/infer?task={task}") as policy:
        for step in QUERY_STEPS:
            policy.infer({key: value[step] for key, value in frames.items()})


def photograph(url: str, task: str, out: Path) -> None:
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("no chromium on PATH: apt-get install -y chromium")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 860})
        page.goto(f"{url}/ui#/tasks")
        page.wait_for_selector(f'tr[data-task="{task}"]')
        page.screenshot(path=str(out / "console-tasks.png"))
        page.goto(f"{url}/ui#/task/{task}")
        expect(page.locator(".demo img.strip")).to_have_count(4)
        page.wait_for_timeout(1500)  # the strips' images
        page.screenshot(path=str(out / "console-task.png"))
        page.goto(f"{url}/ui#/live/{task}")
        expect(page.locator("#history tr")).to_have_count(len(QUERY_STEPS))
        page.wait_for_timeout(1500)
        page.screenshot(path=str(out / "console-live.png"), full_page=True)
        page.goto(f"{url}/ui#/server")
        page.wait_for_selector("#latency-table")
        page.screenshot(path=str(out / "console-server.png"))
        browser.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "docs" / "console")
    parser.add_argument("--task", default="put-pink-egg-in-bowl")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        demos = collect(args.task, Path(scratch) / "demos")
        settings = Settings(data_dir=Path(scratch) / "data")
        with running_server(settings, startup_timeout_s=300) as url:
            rest = RestClient(url, timeout_s=600)  # embedding is slow on a busy machine
            spec = json.loads((demos[0].parent / "task.json").read_text())
            rest.put_task(args.task, prompt=spec["prompt"])
            rest.upload_demos(args.task, demos[:4])
            query(url, args.task, demos[4])
            photograph(url, args.task, args.out)
    print(f"screenshots in {args.out}")


if __name__ == "__main__":
    main()
