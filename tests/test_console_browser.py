"""The web console in a real browser: Debian's headless Chromium driven by Playwright.

A real server (uvicorn on loopback, retrieve-and-play, the small test encoder); the
browser creates a task, uploads a demo file, and watches queries a "robot" (this test)
sends. Skipped, with the reason, where Chromium or Playwright is missing: scripts/setup.sh
installs both where apt-get works. Set RICL_CONSOLE_SCREENSHOTS=DIR to keep screenshots.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from live_server import running_server
from websockets.sync.client import connect

from client.wire import packb, unpackb
from server.settings import Settings

sync_api = pytest.importorskip(
    "playwright.sync_api", reason="playwright is not installed (scripts/setup.sh installs it)"
)
CHROMIUM = os.environ.get("RICL_CHROMIUM") or shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium on PATH: `apt-get install -y chromium` (scripts/setup.sh does it "
    "where apt-get works), or point RICL_CHROMIUM at a Chromium binary",
)
KEY = "console-k3y"
TIMEOUT_MS = 20_000
MSGPACK = {"content-type": "application/msgpack"}
# The machine may be shared: a first inference or an upload can take seconds there.
HTTP = httpx.Client(timeout=60.0)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    with sync_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        yield chromium
        chromium.close()


def serve(tmp_path: Path, api_keys: str = "") -> object:
    settings = Settings(
        data_dir=tmp_path / "data",
        policy="retrieve-and-play",
        encoder=TEST_ENCODER,
        api_keys=api_keys,
        inference_workers=1,
    )
    return running_server(settings)


@pytest.fixture
def page(browser: object) -> Iterator[object]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})  # type: ignore[attr-defined]
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.on("dialog", lambda dialog: dialog.accept())  # confirm() of a delete
    yield page
    context.close()


def screenshot(page: object, name: str) -> None:
    folder = os.environ.get("RICL_CONSOLE_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(folder) / f"{name}.png"), full_page=True)  # type: ignore[attr-defined]


def demo_file(tmp_path: Path, seed: int = 0) -> tuple[Path, dict[str, np.ndarray]]:
    demo = make_demo(steps=12, size=48, seed=seed)
    path = tmp_path / f"demo_{seed:04d}.npz"
    np.savez_compressed(path, **demo)
    return path, demo


def loaded(page: object, selector: str) -> None:
    """Waits until every image the selector names has decoded pixels. Polled from here:
    page.wait_for_function evaluates strings, which the console's CSP forbids."""
    check = (
        "s => [...document.querySelectorAll(s)].length > 0 && "
        "[...document.querySelectorAll(s)].every(i => i.complete && i.naturalWidth > 0)"
    )
    for _ in range(TIMEOUT_MS // 50):
        if page.evaluate(check, selector):  # type: ignore[attr-defined]
            return
        page.wait_for_timeout(50)  # type: ignore[attr-defined]
    raise AssertionError(f"images {selector!r} did not load")


def robot_queries(url: str, demo: dict[str, np.ndarray], steps: list[int]) -> list[dict]:
    """The first over HTTP, the rest over the openpi websocket, as a robot would send them."""
    first = HTTP.post(
        f"{url}/v1/tasks/cube/infer",
        content=packb(observation_from(demo, steps[0])),
        headers=MSGPACK,
    )
    assert first.status_code == 200, first.text
    replies = [unpackb(first.content)]
    with connect(url.replace("http", "ws") + "/infer?task=cube") as ws:
        ws.recv()  # metadata
        for step in steps[1:]:
            ws.send(packb(observation_from(demo, step)))
            replies.append(unpackb(ws.recv()))
    return replies


def test_teach_a_task_and_watch_its_queries(page: object, tmp_path: Path) -> None:
    path, demo = demo_file(tmp_path)
    with serve(tmp_path) as url:
        page.goto(f"{url}/ui")
        page.wait_for_selector("#no-tasks")
        page.fill("#new-task-id", "cube")
        page.fill("#new-task-prompt", "pick up the cube")
        page.click("#create-task-submit")

        page.wait_for_selector("#no-demos")
        page.set_input_files("#demo-files", str(path))
        page.click("#upload")
        status = page.wait_for_selector(".upload-status.ok")
        assert status.inner_text() == "stored as demo-000001 (12 steps)"
        assert page.eval_on_selector("#uploads progress", "p => p.value") == 1
        loaded(page, '.demo[data-demo="demo-000001"] img.strip')
        assert page.inner_text("#task-summary") == "1 demos, 12 steps"
        screenshot(page, "console-task")

        page.click("#to-live")
        page.wait_for_selector("#feed-status.ok")
        replies = robot_queries(url, demo, [2, 5, 9])
        sync_api.expect(page.locator("#history tr")).to_have_count(3)
        page.wait_for_selector("#query-caption >> text=websocket")
        loaded(page, "#query-image, #neighbours img")
        captions = page.locator("#neighbours figcaption").all_inner_texts()
        expected = [
            f"{rank + 1}. {n['demo_id']} step {n['step']}\nd = {n['distance']:.2f}"
            for rank, n in enumerate(replies[-1]["neighbours"])
        ]
        assert captions == expected and len(captions) == 4
        assert page.inner_text('[data-stat="policy"]') == "retrieve-and-play"
        assert "infer" in page.inner_text("#infer-ms")
        screenshot(page, "console-live")

        page.click("#nav-server")
        page.wait_for_selector('#latency-table tr[data-transport="websocket"]')
        assert page.inner_text('[data-info="policy"]') == "retrieve-and-play"
        # p50/p99 as Prometheus's histogram_quantile: linear inside the bucket of the rank.
        buckets = "[{le: 0.1, count: 2}, {le: 0.25, count: 4}, {le: Infinity, count: 4}]"
        p50, p99 = page.evaluate(f"[quantile({buckets}, 0.5), quantile({buckets}, 0.99)]")
        assert p50 == pytest.approx(0.1) and p99 == pytest.approx(0.1 + 0.15 * 1.96 / 2)
        screenshot(page, "console-server")

        page.click("#nav-tasks")
        row = page.wait_for_selector('tr[data-task="cube"]')
        assert row.inner_text().split("\t")[:4] == ["cube", "pick up the cube", "1", "12"]
        screenshot(page, "console-tasks")
        row.query_selector("a").click()
        page.click('.demo[data-demo="demo-000001"] button.danger')  # confirm() is accepted
        page.wait_for_selector("#no-demos")
        assert HTTP.get(f"{url}/v1/tasks/cube/demos").json()["demos"] == []

        page.click("#nav-tasks")
        page.click('tr[data-task="cube"] button.danger')
        page.wait_for_selector("#no-tasks")
        assert HTTP.get(f"{url}/v1/tasks").json()["tasks"] == []


def test_a_refused_upload_shows_the_servers_reason(page: object, tmp_path: Path) -> None:
    bad = tmp_path / "notes.npz"
    bad.write_bytes(b"these are not arrays")
    with serve(tmp_path) as url:
        assert HTTP.put(f"{url}/v1/tasks/cube", json={"prompt": "p"}).status_code == 200
        refusal = HTTP.post(
            f"{url}/v1/tasks/cube/demos",
            content=bad.read_bytes(),
            headers={"content-type": "application/x-npz"},
        )
        assert refusal.status_code in (400, 422)
        page.goto(f"{url}/ui#/task/cube")
        page.wait_for_selector("#no-demos")
        page.set_input_files("#demo-files", str(bad))
        page.click("#upload")
        status = page.wait_for_selector(".upload-status.problem")
        assert status.inner_text().startswith(f"refused ({refusal.status_code})")
        assert refusal.json()["detail"] in page.inner_text("#error-text")
        assert page.is_visible("#no-demos")


def test_the_key_is_asked_once_and_sent_in_a_header_only(page: object, tmp_path: Path) -> None:
    requests: list[tuple[str, dict[str, str]]] = []
    sockets: list[str] = []
    page.on("request", lambda r: requests.append((r.url, r.headers)))
    page.on("websocket", lambda ws: sockets.append(ws.url))
    path, _ = demo_file(tmp_path)
    with serve(tmp_path, api_keys=KEY) as url:
        page.goto(f"{url}/ui")
        page.wait_for_selector("#key-dialog[open]")
        page.fill("#key-input", "wrong")
        page.click("#key-submit")
        page.wait_for_selector("#key-problem >> text=refused that key")
        page.fill("#key-input", KEY)
        page.click("#key-submit")
        page.wait_for_selector("#no-tasks")

        headers = {"authorization": f"Api-Key {KEY}"}
        assert HTTP.put(f"{url}/v1/tasks/cube", json={"prompt": "p"}, headers=headers)
        upload = HTTP.post(
            f"{url}/v1/tasks/cube/demos",
            content=path.read_bytes(),
            headers={**headers, "content-type": "application/x-npz"},
        )
        assert upload.status_code == 201
        page.goto(f"{url}/ui#/live/cube")  # a new view, same tab: no second prompt
        page.wait_for_selector("#feed-status.ok")  # the feed took the key too
        assert not page.is_visible("#key-dialog")

    assert sockets and all(KEY not in u for u in sockets + [u for u, _ in requests])
    task_reads = [h for u, h in requests if u.endswith("/v1/tasks/cube")]
    assert task_reads and all(h.get("authorization") == f"Api-Key {KEY}" for h in task_reads)
