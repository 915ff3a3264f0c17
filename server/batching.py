"""Dynamic batching across connections, off the event loop, with back-pressure.

Requests wait in a bounded queue. A batch is formed as soon as a worker is free:
everything queued at that moment (up to ``max_batch``), plus, when other batches
are already running (the server is under load), whatever arrives within
``window_s``. An idle server therefore adds no waiting; a loaded one amortises
one forward pass over several robots. At most ``workers`` batches run at once, so
a slow batch does not hold up the next. A full queue refuses at once
(``ServerBusy``) instead of growing without bound.

Each thread hop costs: measured on a 2-core VM, handing a query to a worker thread and
its reply back took ~0.2 ms each way. So a request that finds the server idle goes
straight to a worker (not through the queue and the collector task), and a finished
batch wakes its waiters with one callback on the loop (not an awaiting task).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

Job = TypeVar("Job")
Result = TypeVar("Result")


class ServerBusy(RuntimeError):
    """The inference queue is full; the client should back off and retry."""


class Batcher(Generic[Job, Result]):
    def __init__(
        self,
        run_batch: Callable[[list[Job]], list[Result | BaseException]],
        max_batch: int = 8,
        window_s: float = 0.002,
        max_queue: int = 64,
        workers: int = 2,
    ) -> None:
        self._run_batch = run_batch
        self.max_batch = max_batch
        self.window_s = window_s
        self.max_queue = max_queue
        self.workers = workers
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="infer")
        self._queue: asyncio.Queue[tuple[Job, asyncio.Future[Result]]] | None = None
        self._slots: asyncio.Semaphore | None = None
        self._loop_task: asyncio.Task[None] | None = None
        self.in_flight = 0

    def queued(self) -> int:
        """Jobs waiting for a worker (not those already in a running batch)."""
        return self._queue.qsize() if self._queue is not None else 0

    def _start(self) -> None:
        self._queue = asyncio.Queue(maxsize=self.max_queue)
        self._slots = asyncio.Semaphore(self.workers)
        self._loop_task = asyncio.get_running_loop().create_task(self._collect_forever())

    async def submit(self, job: Job) -> Result:
        if self._loop_task is None or self._loop_task.done():
            self._start()
        assert self._queue is not None
        assert self._slots is not None
        future: asyncio.Future[Result] = asyncio.get_running_loop().create_future()
        if self.in_flight == 0 and self._queue.empty() and not self._slots.locked():
            await self._slots.acquire()  # free, so it returns at once
            self._dispatch([(job, future)])
            return await future
        try:
            self._queue.put_nowait((job, future))
        except asyncio.QueueFull:
            raise ServerBusy(
                f"server busy: {self.max_queue} requests already queued for inference; "
                "retry after a short back-off"
            ) from None
        return await future

    async def _collect_forever(self) -> None:
        assert self._queue is not None and self._slots is not None
        while True:
            first = await self._queue.get()
            await self._slots.acquire()
            batch = [first]
            self._drain_into(batch)
            if self.in_flight > 0 and len(batch) < self.max_batch and self.window_s > 0:
                await self._wait_for_more(batch)
            self._dispatch(batch)

    def _drain_into(self, batch: list) -> None:
        assert self._queue is not None
        while len(batch) < self.max_batch and not self._queue.empty():
            batch.append(self._queue.get_nowait())

    async def _wait_for_more(self, batch: list) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.window_s
        while len(batch) < self.max_batch:
            remaining = deadline - loop.time()
            if remaining <= 0:
                return
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except TimeoutError:
                return

    def _dispatch(self, batch: list[tuple[Job, asyncio.Future[Result]]]) -> None:
        """On the loop, holding a worker slot: run the batch on a worker thread."""
        self.in_flight += 1
        loop = asyncio.get_running_loop()
        work = self._pool.submit(self._run_batch, [job for job, _ in batch])

        def finished(work: Future) -> None:  # on the worker thread
            with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
                loop.call_soon_threadsafe(self._finish, batch, work)

        work.add_done_callback(finished)

    def _finish(self, batch: list[tuple[Job, asyncio.Future[Result]]], work: Future) -> None:
        """On the loop: free the slot, hand every waiter its outcome."""
        assert self._slots is not None
        self.in_flight -= 1
        self._slots.release()
        try:
            outcomes = work.result()
            if len(outcomes) != len(batch):
                raise RuntimeError(f"run_batch gave {len(outcomes)} outcomes for {len(batch)} jobs")
        except BaseException as exc:  # the whole batch failed: every waiter hears why
            outcomes = [exc] * len(batch)
        for (_, future), outcome in zip(batch, outcomes, strict=True):
            if future.done():  # the client went away
                continue
            if isinstance(outcome, BaseException):
                future.set_exception(outcome)
            else:
                future.set_result(outcome)

    def close(self) -> None:
        if self._loop_task is not None:
            self._loop_task.cancel()
        self._pool.shutdown(wait=False, cancel_futures=True)
