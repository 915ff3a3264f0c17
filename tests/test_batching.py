"""The dynamic batcher: batches form under load, an idle server adds no wait, queue bounded."""

from __future__ import annotations

import asyncio
import time

import pytest

from server.batching import Batcher, ServerBusy


class SlowDoubler:
    """A 'model' whose cost is mostly per call, not per item (like a forward pass)."""

    def __init__(self, call_s: float = 0.05) -> None:
        self.call_s = call_s
        self.calls: list[list[int]] = []

    def __call__(self, jobs: list[int]) -> list[int | BaseException]:
        self.calls.append(list(jobs))
        time.sleep(self.call_s)
        return [ValueError("odd one out") if job == -1 else 2 * job for job in jobs]


def test_concurrent_requests_share_forward_passes() -> None:
    model = SlowDoubler()
    batcher = Batcher(model, max_batch=8, window_s=0.005, workers=1)

    async def scenario() -> list[int]:
        return await asyncio.gather(*(batcher.submit(i) for i in range(16)))

    results = asyncio.run(scenario())
    batcher.close()
    assert results == [2 * i for i in range(16)]
    assert len(model.calls) <= 3  # 16 requests, batches of up to 8
    assert max(len(call) for call in model.calls) == 8


def test_idle_server_runs_a_lone_request_at_once() -> None:
    model = SlowDoubler(call_s=0.0)
    batcher = Batcher(model, max_batch=8, window_s=0.5, workers=2)

    async def scenario() -> float:
        start = time.perf_counter()
        await batcher.submit(1)
        return time.perf_counter() - start

    elapsed = asyncio.run(scenario())
    batcher.close()
    assert elapsed < 0.25  # the 0.5 s window only applies while other batches run


def test_full_queue_says_busy_and_errors_reach_their_own_request() -> None:
    model = SlowDoubler(call_s=0.2)
    batcher = Batcher(model, max_batch=1, window_s=0.0, max_queue=2, workers=1)

    async def scenario() -> list:
        first = asyncio.ensure_future(batcher.submit(1))
        await asyncio.sleep(0.05)  # the first is running; two more fill the queue
        queued = [asyncio.ensure_future(batcher.submit(n)) for n in (-1, 3)]
        await asyncio.sleep(0)
        with pytest.raises(ServerBusy, match="server busy"):
            await batcher.submit(4)
        return await asyncio.gather(first, *queued, return_exceptions=True)

    first, failed, third = asyncio.run(scenario())
    batcher.close()
    assert first == 2 and third == 6
    assert isinstance(failed, ValueError)
