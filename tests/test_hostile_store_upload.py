"""Issue 16, items 3, 4 and 6 over HTTP: uploads parse off the event loop, an .npz is refused
from its headers before it inflates, uploads at once are bounded, a retry with the same
Idempotency-Key never duplicates, resource errors are 503, a re-created task refuses an
upload that started before it."""

from __future__ import annotations

import asyncio
import errno
import io
import os
import tracemalloc

import numpy as np
import pytest
from conftest import make_demo
from fastapi.testclient import TestClient

from client import schema
from client.wire import packb
from retrieval_store import store as store_module
from retrieval_store.demo import DemoError
from server.demo_upload import inflation_cap, parse_demo_body
from server.routers import demos as demos_router

MSGPACK = {"content-type": "application/msgpack"}
NPZ = "application/x-npz"


@pytest.fixture
def task(client: TestClient) -> TestClient:
    assert client.put("/v1/tasks/t", json={"prompt": "p"}).status_code in (200, 201)
    return client


def npz(payload: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **payload)
    return buffer.getvalue()


def upload(client: TestClient, body: bytes, headers: dict[str, str] | None = None):  # type: ignore[no-untyped-def]
    return client.post("/v1/tasks/t/demos", content=body, headers={**MSGPACK, **(headers or {})})


def test_upload_parsing_runs_off_the_event_loop(
    task: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    on_loop: list[bool] = []
    real_parse = demos_router.parse_demo_body

    def recording_parse(*args, **kwargs):  # type: ignore[no-untyped-def]
        try:
            asyncio.get_running_loop()
            on_loop.append(True)
        except RuntimeError:
            on_loop.append(False)
        return real_parse(*args, **kwargs)

    monkeypatch.setattr(demos_router, "parse_demo_body", recording_parse)
    assert upload(task, packb(make_demo(steps=3))).status_code == 201
    assert on_loop == [False]


def test_an_npz_over_the_limits_is_refused_from_its_headers() -> None:
    demo = make_demo(steps=4, size=16)
    demo[schema.SIDE_IMAGE] = np.zeros((4, 4096, 4096, 3), np.uint8)  # 201 MB, over 2048 px
    body = npz(demo)
    assert len(body) < 2_000_000
    tracemalloc.start()
    try:
        with pytest.raises(DemoError, match="sides must be between 8 and 2048"):
            parse_demo_body(body, NPZ, 3000, stored_side=64)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20, f"{peak / 2**20:.0f} MB allocated: the member was inflated"


def test_the_inflation_cap_follows_the_steps_and_the_stored_image_size() -> None:
    demo = make_demo(steps=10, size=64)
    cap = inflation_cap(10, 32)
    assert cap < 10 * 3 * 64 * 64 * 3  # these frames are larger than the store keeps
    with pytest.raises(DemoError, match="inflates to"):
        parse_demo_body(npz(demo), NPZ, 10, stored_side=32)
    assert parse_demo_body(npz(demo), NPZ, 10, stored_side=64).length == 10
    assert inflation_cap(3000, 224) < 1.4e9


def test_missing_keys_are_refused_before_inflating() -> None:
    demo = make_demo(steps=3)
    del demo[schema.ACTIONS]
    with pytest.raises(DemoError, match="missing"):
        parse_demo_body(npz(demo), NPZ, 3000, stored_side=64)


def test_uploads_at_once_are_bounded(task: TestClient) -> None:
    slots = task.app.state.ricl.upload_slots  # type: ignore[attr-defined]
    held = 0
    while slots.acquire(blocking=False):
        held += 1
    try:
        busy = upload(task, packb(make_demo(steps=3)))
    finally:
        for _ in range(held):
            slots.release()
    assert held >= 1
    assert busy.status_code == 503 and busy.headers["retry-after"].isdigit()
    assert "busy" in busy.json()["detail"]
    assert upload(task, packb(make_demo(steps=3))).status_code == 201


def test_a_retry_with_the_same_idempotency_key_never_duplicates(task: TestClient) -> None:
    body = packb(make_demo(steps=3))
    first = upload(task, body, {"Idempotency-Key": "robot-1:episode-7"})
    again = upload(task, body, {"Idempotency-Key": "robot-1:episode-7"})
    assert first.status_code == again.status_code == 201
    assert again.json()["demo_id"] == first.json()["demo_id"]
    assert len(task.get("/v1/tasks/t/demos").json()["demos"]) == 1
    other = upload(task, packb(make_demo(steps=4)), {"Idempotency-Key": "robot-1:episode-7"})
    assert other.status_code == 409 and "different upload" in other.json()["detail"]
    bad = upload(task, body, {"Idempotency-Key": "not ok/../x"})
    assert bad.status_code == 422


def test_a_resource_error_is_503_and_stores_nothing(
    task: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(store_module, "_save_npy", disk_full)
    response = upload(task, packb(make_demo(steps=3)))
    assert response.status_code == 503, response.text
    assert "free disk space" in response.json()["detail"] and "retry-after" in response.headers
    monkeypatch.undo()
    assert task.get("/v1/tasks/t/demos").json()["demos"] == []


def test_an_upload_started_before_a_recreate_is_refused(
    task: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = task.app.state.ricl.store  # type: ignore[attr-defined]
    real_parse = demos_router.parse_demo_body

    def recreate_then_parse(*args, **kwargs):  # type: ignore[no-untyped-def]
        store.delete_task("t")
        store.put_task("t", "a new life")
        return real_parse(*args, **kwargs)

    monkeypatch.setattr(demos_router, "parse_demo_body", recreate_then_parse)
    response = upload(task, packb(make_demo(steps=3)))
    assert response.status_code == 404 and "deleted" in response.json()["detail"]
    assert task.get("/v1/tasks/t/demos").json()["demos"] == []
