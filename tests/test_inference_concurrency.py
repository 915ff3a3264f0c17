"""Inference runs off the event loop: a slow robot does not hold up a second one.

The slow robot's policy call blocks until the test releases it, so the order is set by
events; the timeouts only stop a hang."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import numpy as np
from conftest import make_demo
from test_store import CountingEncoder, as_demo

from retrieval_store.store import RetrievalStore
from server.adapters import parse_observation
from server.inference import InferenceEngine
from server.metrics import Metrics
from server.policies import RetrieveAndPlay
from server.policies.base import Neighbour, PolicyResult, Query

HANG_S = 30.0


class SlowWhenAsked(RetrieveAndPlay):
    """Retrieve-and-play that, when the state's first joint is positive, signals
    ``started`` and blocks until ``release``."""

    def __init__(self) -> None:
        super().__init__()
        self.started, self.release = threading.Event(), threading.Event()

    def infer_batch(
        self, queries: list[Query], neighbours: list[list[Neighbour]]
    ) -> list[PolicyResult]:
        if queries[0].state[0] > 0:
            self.started.set()
            assert self.release.wait(HANG_S), "the test never released the slow robot"
        return super().infer_batch(queries, neighbours)


def observation(slow: bool) -> dict:
    image = np.zeros((32, 32, 3), np.uint8)
    state = np.full(8, 0.5 if slow else -0.5, np.float32)
    return {
        "observation/top_image": image,
        "observation/side_image": image,
        "observation/wrist_image": image,
        "observation/state": state,
    }


def test_second_robot_is_not_held_behind_the_first(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "p")
    store.add_demo("t", as_demo(make_demo(steps=5, size=32)))
    policy = SlowWhenAsked()
    engine = InferenceEngine(policy, store.encoder, store, Metrics(), 4, workers=2)

    async def scenario() -> bool:
        slow = asyncio.create_task(engine.infer(parse_observation(observation(True)), "t", "t"))
        deadline = time.monotonic() + HANG_S
        while not policy.started.is_set():  # the loop runs while the slow call blocks
            assert time.monotonic() < deadline, "the slow robot's call never started"
            await asyncio.sleep(0.001)
        fast = engine.infer(parse_observation(observation(False)), "t", "t")
        await asyncio.wait_for(fast, HANG_S)  # behind the slow one, it would time out
        slow_still_running = not slow.done()
        policy.release.set()
        await asyncio.wait_for(slow, HANG_S)
        return slow_still_running

    assert asyncio.run(scenario()), "the fast robot was answered only after the slow one"
    engine.close()
