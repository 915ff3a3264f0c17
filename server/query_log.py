"""The last queries of each task, in memory, for the console (RICL_QUERY_LOG entries a task).

An entry is recorded on the event loop once a query is answered, whatever its transport:
the reply's neighbours, weight, token statistics and timing, plus the query's top image
subsampled by striding (a copy of at most THUMBNAIL_SIDE^2 pixels, no filtering: a proper
resize would cost milliseconds), channels first, since numpy copies a strided (H, W, 3)
array three bytes at a time (4x slower). Images are encoded only when someone asks for one.
Memory is bounded twice: entries per task, and MAX_LOGGED_TASKS tasks (the least recently
queried task's log goes first).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

THUMBNAIL_SIDE = 128  # longest side of a logged query image, at most
MAX_LOGGED_TASKS = 32
# Reply keys worth showing, beside neighbours and timing: the weight and the decoding.
REPLY_STATS = (
    "policy",
    "action_head",
    "interpolation_weight",
    "decode_ok",
    "decode_problem",
    "action_tokens",
    "neighbours_used",
    "differs_from_neighbour",
    "context_gate",
    "warnings",
)


def thumbnail(image: np.ndarray, side: int = THUMBNAIL_SIDE) -> np.ndarray:
    """(C, h, w): every k-th pixel of an (H, W, C) image, k the smallest stride that fits its
    longest side into `side`."""
    stride = max(1, math.ceil(max(image.shape[:2]) / side))
    return np.ascontiguousarray(image.transpose(2, 0, 1)[:, ::stride, ::stride])


def reply_stats(reply: Mapping[str, Any]) -> dict[str, Any]:
    """The REPLY_STATS keys of a reply, numpy scalars as Python numbers (for JSON). The
    engine's own neighbours and timing are Python numbers already."""
    return {
        key: value.item() if isinstance(value, np.generic) else value
        for key in REPLY_STATS
        if (value := reply.get(key)) is not None
    }


@dataclass
class LoggedQuery:
    query_id: int  # increasing over the whole server, so a feed can resume after one
    task_id: str
    time: float
    transport: str
    planar_top: np.ndarray = field(repr=False)  # (C, h, w), as `thumbnail` made it
    neighbours: list[dict[str, Any]]
    server_timing: dict[str, float]
    stats: dict[str, Any]  # the REPLY_STATS keys the reply had

    @property
    def top_image(self) -> np.ndarray:
        """(h, w, C), a view."""
        return self.planar_top.transpose(1, 2, 0)

    def to_json(self) -> dict[str, Any]:
        return {
            "query_id": self.query_id,
            "task_id": self.task_id,
            "time": self.time,
            "transport": self.transport,
            "top_image": f"/v1/tasks/{self.task_id}/queries/{self.query_id}/top",
            "top_image_shape": list(self.top_image.shape),
            "neighbours": self.neighbours,
            "server_timing": self.server_timing,
            **self.stats,
        }


class QueryLog:
    """Per-task ring buffers of answered queries; `wait` lets a feed sleep until a new one.

    Used from the event loop only (recording, reading and waking waiters need no lock).
    Logs are kept per life of a task (its incarnation): a task deleted and created again
    starts with an empty log, and the old one ages out like any other."""

    def __init__(self, per_task: int, max_tasks: int = MAX_LOGGED_TASKS) -> None:
        self.per_task = per_task
        self.max_tasks = max_tasks
        self.instance = uuid.uuid4().hex  # query ids restart with the server: in cache keys
        self._logs: OrderedDict[tuple[str, str], deque[LoggedQuery]] = OrderedDict()
        self._ids = itertools.count(1)
        self._waiters: set[asyncio.Event] = set()

    @property
    def enabled(self) -> bool:
        return self.per_task > 0

    def record(
        self, task: tuple[str, str], transport: str, top: np.ndarray, reply: Mapping
    ) -> None:
        """`task`: (task id, incarnation)."""
        if not self.enabled:
            return
        entry = LoggedQuery(
            next(self._ids),
            task[0],
            time.time(),
            transport,
            thumbnail(top),
            neighbours=list(reply.get("neighbours", [])),
            server_timing=dict(reply.get("server_timing", {})),  # the websocket adds to it later
            stats=reply_stats(reply),
        )
        log = self._logs.pop(task, None) or deque(maxlen=self.per_task)
        log.append(entry)
        self._logs[task] = log  # now the most recently queried
        while len(self._logs) > self.max_tasks:
            self._logs.popitem(last=False)
        for waiter in self._waiters:
            waiter.set()

    def entries(
        self, task: tuple[str, str], after: int = 0, limit: int | None = None
    ) -> list[LoggedQuery]:
        """Oldest first: those newer than query `after`, the last `limit` of them."""
        found = [e for e in self._logs.get(task, ()) if e.query_id > after]
        return found[-limit:] if limit else found

    def find(self, task: tuple[str, str], query_id: int) -> LoggedQuery | None:
        return next((e for e in self._logs.get(task, ()) if e.query_id == query_id), None)

    async def wait(self, task: tuple[str, str], after: int) -> list[LoggedQuery]:
        """The entries newer than `after`, once there is at least one."""
        waiter = asyncio.Event()
        self._waiters.add(waiter)
        try:
            while not (found := self.entries(task, after)):
                waiter.clear()
                await waiter.wait()
            return found
        finally:
            self._waiters.discard(waiter)
