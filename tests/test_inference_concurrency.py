"""Inference runs off the event loop: a slow robot does not hold up a second one."""

from __future__ import annotations

import asyncio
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

SLOW_S = 1.0


class SlowWhenAsked(RetrieveAndPlay):
    """Retrieve-and-play that sleeps when the state's first joint is positive."""

    def infer_batch(
        self, queries: list[Query], neighbours: list[list[Neighbour]]
    ) -> list[PolicyResult]:
        if queries[0].state[0] > 0:
            time.sleep(SLOW_S)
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
    engine = InferenceEngine(SlowWhenAsked(), store.encoder, store, Metrics(), 4, workers=2)

    async def scenario() -> tuple[float, float, float]:
        t0 = time.perf_counter()

        async def timed(coro) -> float:
            await coro
            return time.perf_counter() - t0

        slow = asyncio.create_task(
            timed(engine.infer(parse_observation(observation(True)), "t", "test"))
        )
        await asyncio.sleep(0.05)
        fast = asyncio.create_task(
            timed(engine.infer(parse_observation(observation(False)), "t", "test"))
        )
        tick = asyncio.create_task(timed(asyncio.sleep(0.1)))  # the event loop keeps running
        return await slow, await fast, await tick

    slow_done, fast_done, tick_done = asyncio.run(scenario())
    engine.close()
    assert slow_done >= SLOW_S
    assert fast_done < SLOW_S / 2, f"fast robot waited {fast_done:.2f}s behind the slow one"
    assert tick_done < SLOW_S / 2
