"""A live server with its gRPC face on a free port, for tests/test_grpc_*.py: the app, a
channel, a demo upload stream, and the inference worker held on demand."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
from conftest import TEST_ENCODER
from fastapi import FastAPI
from live_server import free_port, running_server

from client.grpc_tasks import demo_header, step_batches
from client.rpc import ricl_pb2 as pb
from client.rpc import ricl_pb2_grpc
from server.app import create_app
from server.settings import Settings


@dataclass
class Served:
    url: str  # http://127.0.0.1:PORT
    app: FastAPI
    channel: grpc.Channel
    metadata: tuple[tuple[str, str], ...] = ()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.app.state.grpc_port}"

    @property
    def policy(self) -> ricl_pb2_grpc.PolicyStub:
        return ricl_pb2_grpc.PolicyStub(self.channel)

    @property
    def tasks(self) -> ricl_pb2_grpc.TasksStub:
        return ricl_pb2_grpc.TasksStub(self.channel)


@contextmanager
def serving(data_dir: Path, **overrides: object) -> Iterator[Served]:
    """The app on a free HTTP port and its gRPC face on another (conftest turns the face
    off for every other test; a port taken meanwhile fails to bind, as reuse is off)."""
    settings = Settings(
        data_dir=data_dir,
        policy="retrieve-and-play",
        encoder=TEST_ENCODER,
        grpc_port=free_port(),
        **overrides,
    )
    app = create_app(settings, guarded_transport=True)
    with running_server(settings, app=app) as url:
        channel = grpc.insecure_channel(f"127.0.0.1:{settings.grpc_port}")
        try:
            yield Served(url, app, channel)
        finally:
            channel.close()


def upload(
    task_id: str, demo: dict[str, np.ndarray], key: str = "", batch_bytes: int = 100_000
) -> Iterator[pb.DemoUpload]:
    yield demo_header(task_id, demo, key)
    yield from step_batches(demo, batch_bytes)


@dataclass
class Held:
    """The (only) inference worker held on its next batch, and the submissions counted."""

    release: threading.Event
    submitted: list[object]
    queued: Callable[[], int]

    def wait_for(self, submitted: int, queued: int, timeout_s: float = 10.0) -> None:
        """Until ``submitted`` jobs reached the batcher and ``queued`` of them wait in its
        queue (the batcher's collector holds one more while the worker is busy)."""
        deadline = time.monotonic() + timeout_s
        while len(self.submitted) != submitted or self.queued() != queued:
            assert time.monotonic() < deadline, (len(self.submitted), self.queued())
            time.sleep(0.005)


@contextmanager
def worker_held(served: Served) -> Iterator[Held]:
    batcher = served.app.state.ricl.engine.batcher
    run_batch, submit, first = batcher._run_batch, batcher.submit, threading.Event()
    held = Held(threading.Event(), [], lambda: batcher._queue.qsize() if batcher._queue else 0)

    def blocking(jobs: list) -> list:
        if not first.is_set():
            first.set()
            held.release.wait(timeout=30)
        return run_batch(jobs)

    async def counted(job: object) -> object:
        held.submitted.append(job)
        return await submit(job)

    batcher._run_batch, batcher.submit = blocking, counted
    try:
        yield held
    finally:
        held.release.set()
        batcher._run_batch, batcher.submit = run_batch, submit
