"""The dynamic batcher: batches form under load, an idle server adds no wait, queue bounded.

Ordered by events, not sleeps: the 'model' blocks until the test releases it, and the
test waits for conditions (jobs queued, a call started); timeouts only stop a hang.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import pytest

from server.batching import Batcher, ServerBusy

HANG_S = 30.0  # generous: only a broken batcher gets near it


class GatedDoubler:
    """A 'model' that doubles its jobs once ``release`` is set; ``calls`` records batches."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls: list[list[int]] = []

    def __call__(self, jobs: list[int]) -> list[int | BaseException]:
        self.calls.append(list(jobs))
        assert self.release.wait(HANG_S), "the test never released the model"
        return [ValueError("odd one out") if job == -1 else 2 * job for job in jobs]


async def until(condition: Callable[[], bool]) -> None:
    """Yield to the loop (and the worker threads) until ``condition`` holds."""
    deadline = time.monotonic() + HANG_S
    while not condition():
        assert time.monotonic() < deadline, "condition never held"
        await asyncio.sleep(0.001)


def _queued(batcher: Batcher) -> int:
    return batcher._queue.qsize() if batcher._queue is not None else 0


def test_concurrent_requests_share_forward_passes() -> None:
    model = GatedDoubler()
    batcher = Batcher(model, max_batch=8, window_s=0.005, workers=1)

    async def scenario() -> list[int]:
        jobs = [asyncio.ensure_future(batcher.submit(i)) for i in range(16)]
        # The first call holds the only worker; the collector holds the next request
        # (waiting for the worker) and the rest queue up.
        await until(lambda: bool(model.calls) and len(model.calls[0]) + _queued(batcher) == 15)
        model.release.set()
        return await asyncio.wait_for(asyncio.gather(*jobs), HANG_S)

    results = asyncio.run(scenario())
    batcher.close()
    assert results == [2 * i for i in range(16)]
    assert len(model.calls) <= 3  # 16 requests, batches of up to 8
    assert max(len(call) for call in model.calls) == 8


def test_idle_server_runs_a_lone_request_at_once() -> None:
    """The window applies only while other batches run: with an hour's window, a lone
    request that waited for it would hit the timeout."""
    model = GatedDoubler()
    model.release.set()
    batcher = Batcher(model, max_batch=8, window_s=3600.0, workers=2)

    async def scenario() -> int:
        return await asyncio.wait_for(batcher.submit(1), HANG_S)

    assert asyncio.run(scenario()) == 2
    batcher.close()


def test_full_queue_says_busy_and_errors_reach_their_own_request() -> None:
    model = GatedDoubler()
    batcher = Batcher(model, max_batch=1, window_s=0.0, max_queue=1, workers=1)

    async def scenario() -> list:
        first = asyncio.ensure_future(batcher.submit(1))
        await until(lambda: len(model.calls) == 1)  # running, holding the only worker
        failing = asyncio.ensure_future(batcher.submit(-1))
        await until(lambda: failing_taken(failing))  # the collector holds it, waiting
        third = asyncio.ensure_future(batcher.submit(3))
        await until(lambda: _queued(batcher) == 1)  # the queue is full
        with pytest.raises(ServerBusy, match="server busy"):
            await batcher.submit(4)
        model.release.set()
        return await asyncio.wait_for(
            asyncio.gather(first, failing, third, return_exceptions=True), HANG_S
        )

    def failing_taken(task: asyncio.Future) -> bool:
        # submit() has run (the task waits on its future) and the queue is empty again.
        return not task.done() and task._fut_waiter is not None and _queued(batcher) == 0  # type: ignore[attr-defined]

    first, failed, third = asyncio.run(scenario())
    batcher.close()
    assert first == 2 and third == 6
    assert isinstance(failed, ValueError)
    assert model.calls == [[1], [-1], [3]]


def test_a_request_that_finds_the_server_idle_skips_the_queue() -> None:
    """The first of a burst goes to the idle worker at once, alone (no hop through the
    queue and the collector); the rest queue behind it and share the next batch."""
    model = GatedDoubler()
    batcher = Batcher(model, max_batch=8, window_s=0.0, workers=1)

    async def scenario() -> list[int]:
        jobs = [asyncio.ensure_future(batcher.submit(i)) for i in range(5)]
        await until(lambda: bool(model.calls) and _queued(batcher) + 1 == 4)
        model.release.set()
        return await asyncio.wait_for(asyncio.gather(*jobs), HANG_S)

    results = asyncio.run(scenario())
    batcher.close()
    assert results == [0, 2, 4, 6, 8]
    assert model.calls == [[0], [1, 2, 3, 4]]
