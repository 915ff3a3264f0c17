"""AsyncChunkExecutor: the next chunk is asked for in the background, the newest chunk wins
from the step its observation was taken, and the robot waits only when it must."""

from __future__ import annotations

import threading
import time
from concurrent.futures import wait

import numpy as np
import pytest

from client.chunking import AsyncChunkExecutor, ChunkExecutor, lead_steps

HORIZON = 15


def chunk_for(step: int) -> np.ndarray:
    """Action i is meant for control step ``step + i``: it carries (step + i) / 1000."""
    chunk = np.zeros((HORIZON, 8), np.float32)
    chunk[:, 0] = (step + np.arange(HORIZON)) / 1000
    return chunk


class StepPolicy:
    """Replies with chunk_for(the observation's step), after ``delay_s``; logs calls."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.steps: list[int] = []
        self.threads: set[str] = set()

    def infer(self, obs: dict) -> dict:
        self.steps.append(obs["step"])
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay_s)
        return {"actions": chunk_for(obs["step"])}

    def reset(self) -> None:
        pass


class GatedPolicy(StepPolicy):
    """Every reply after the first waits until the test opens the gate."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()

    def infer(self, obs: dict) -> dict:
        if self.steps:
            self.gate.wait(timeout=10)
        return super().infer(obs)


def run_paced(executor: ChunkExecutor, steps: int, control_hz: float) -> list[float]:
    """A real-time robot loop: one act() per control period; the executed step markers."""
    start, markers = time.perf_counter(), []
    for t in range(steps):
        markers.append(float(executor.act({"step": t})[0]))
        time.sleep(max(0.0, start + (t + 1) / control_hz - time.perf_counter()))
    return markers


def test_the_loop_never_waits_while_the_round_trip_is_under_half_a_chunk() -> None:
    # 50 Hz: a chunk lasts 300 ms; a 60 ms round trip is 3 steps. One query is in flight
    # at a time, so a chunk must cover its own round trip and the next one's.
    policy = StepPolicy(delay_s=0.06)
    executor = AsyncChunkExecutor(policy, control_hz=50)
    try:
        markers = run_paced(executor, 45, control_hz=50)
    finally:
        executor.close()
    assert executor.waits == 1  # the episode's first step only
    np.testing.assert_allclose(markers, np.arange(45) / 1000, atol=1e-6)  # each on time
    # back to back: one query per round trip (~4 steps), all of them from the worker
    assert executor.num_queries >= 45 // 5 and "MainThread" not in policy.threads


def test_the_synchronous_executor_waits_for_every_query() -> None:
    executor = ChunkExecutor(StepPolicy())
    for t in range(9):
        executor.act({"step": t})
    assert executor.waits == executor.num_queries == 3


def test_the_newest_chunk_wins_from_its_observations_step() -> None:
    policy = GatedPolicy()
    executor = AsyncChunkExecutor(policy, lead=2)
    markers = []
    try:
        for t in range(8):
            markers.append(float(executor.act({"step": t})[0]))
            if t == 4:  # the reply to step 1's observation lands before step 5
                policy.gate.set()
                wait([executor._in_flight.reply])
    finally:
        executor.close()
    # Step 0 waits. At step 1, 2 steps are left of chunk 0's window (steps 0-2): within
    # the lead, so step 1's observation goes out. Its chunk arrives at step 5: its actions
    # 0-3 were meant for steps 1-4 (run from chunk 0), execution goes on from its action 4.
    np.testing.assert_allclose(markers, np.arange(8) / 1000, atol=1e-6)
    first, second = executor.queries[:2]
    assert (first.step, first.started, first.executed) == (0, 0, 5)
    assert (second.step, second.started) == (1, 5)
    assert second.latency_ms >= 0 and executor.waits == 1
    assert policy.steps[:3] == [0, 1, 5]  # the window of chunk 1 ends at step 4: ask again


def test_a_round_trip_longer_than_the_chunk_makes_the_loop_wait() -> None:
    executor = AsyncChunkExecutor(StepPolicy(delay_s=0.02), lead=0)
    try:
        markers = [float(executor.act({"step": t})[0]) for t in range(2 * HORIZON)]
    finally:
        executor.close()
    assert executor.waits >= 2  # an unpaced loop runs through a chunk before its successor
    assert markers == sorted(markers)  # never back in time


def test_lead_steps_follow_the_slowest_recent_round_trip() -> None:
    assert lead_steps(130.0, 15) == 2 and lead_steps(134.0, 15) == 3
    assert lead_steps(0.0, 15) == 0
    executor = AsyncChunkExecutor(StepPolicy(), control_hz=15, recent=2)
    assert executor.lead_steps() == 0
    executor.act({"step": 0})
    for latency, query in zip([300.0, 100.0, 60.0], [executor.queries[0]] * 3, strict=True):
        executor.queries.append(query.__class__(**{**query.__dict__, "latency_ms": latency}))
    assert executor.lead_steps() == 2  # 100 and 60 ms are the last two: 100 ms -> 2 steps
    executor.close()
    with pytest.raises(ValueError, match="control_hz"):
        AsyncChunkExecutor(StepPolicy(), control_hz=0)


def test_reset_drops_the_reply_in_flight() -> None:
    policy = GatedPolicy()
    executor = AsyncChunkExecutor(policy, lead=HORIZON)
    try:
        executor.act({"step": 0})
        executor.act({"step": 1})  # goes out at once: the lead covers the whole window
        policy.gate.set()
        executor.reset()
        assert executor.num_queries == 0 and executor.waits == 0 and executor.step == 0
        assert executor.act({"step": 0})[0] == 0.0 and executor.num_queries == 1
    finally:
        executor.close()
