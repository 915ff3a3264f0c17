"""ChunkExecutor: RICL's 3-then-8 execution schedule, clipping and gripper binarisation."""

from __future__ import annotations

import numpy as np
import pytest

from client.chunking import ChunkExecutor, chunk_from_result, postprocess_action


class ScriptedPolicy:
    """Returns the chunks it was given, in order; records what it saw."""

    def __init__(self, chunks: list[np.ndarray], key: str = "actions") -> None:
        self.chunks = list(chunks)
        self.key = key
        self.observations: list[dict] = []
        self.resets = 0

    def infer(self, obs: dict) -> dict:
        self.observations.append(obs)
        return {self.key: self.chunks[len(self.observations) - 1], "server_timing": {"infer_ms": 1}}

    def reset(self) -> None:
        self.resets += 1


def open_chunk(query: int, gripper_last: float = 0.0) -> np.ndarray:
    """A 15x8 chunk whose joint velocities encode (query, index) as query/10 + index/1000."""
    chunk = np.zeros((15, 8), np.float32)
    chunk[:, :7] = query / 10 + np.arange(15)[:, None] / 1000
    chunk[-1, 7] = gripper_last
    return chunk


def test_three_actions_per_chunk_before_grasp() -> None:
    policy = ScriptedPolicy([open_chunk(q) for q in range(4)])
    executor = ChunkExecutor(policy)
    actions = [executor.act({"step": t}) for t in range(9)]
    assert executor.num_queries == 3
    assert [o["step"] for o in policy.observations] == [0, 3, 6]
    # Each query's first three actions, in order.
    expected = [q / 10 + i / 1000 for q in range(3) for i in range(3)]
    np.testing.assert_allclose([a[0] for a in actions], expected, atol=1e-6)
    assert all(q.executed == 3 and not q.grasped for q in executor.queries)


def test_switches_to_eight_once_a_chunk_ends_in_a_grasp_and_stays() -> None:
    chunks = [open_chunk(0), open_chunk(1, gripper_last=0.95), open_chunk(2), open_chunk(3)]
    policy = ScriptedPolicy(chunks)
    executor = ChunkExecutor(policy)
    for t in range(3 + 8 + 8 + 1):
        executor.act({"step": t})
    assert [o["step"] for o in policy.observations] == [0, 3, 11, 19]
    assert [q.executed for q in executor.queries] == [3, 8, 8, 8]
    assert [q.grasped for q in executor.queries] == [False, True, True, True]
    assert executor.grasped


def test_grasp_threshold_is_strict_and_uses_the_last_action() -> None:
    at_threshold = open_chunk(0, gripper_last=0.9)
    early_close = open_chunk(1)
    early_close[0, 7] = 1.0  # closes early in the chunk but reopens by its end
    executor = ChunkExecutor(ScriptedPolicy([at_threshold, early_close, open_chunk(2)]))
    for _ in range(7):
        executor.act({})
    assert [q.executed for q in executor.queries] == [3, 3, 3]
    assert not executor.grasped


def test_actions_are_clipped_and_gripper_binarised() -> None:
    chunk = np.zeros((15, 8), np.float32)
    chunk[0] = [2.0, -3.0, 0.5, -0.5, 1.0, -1.0, 0.0, 0.51]
    chunk[1, 7] = 0.5
    chunk[2, 7] = -4.0
    executor = ChunkExecutor(ScriptedPolicy([chunk]))
    first, second, third = (executor.act({}) for _ in range(3))
    assert first.dtype == np.float32 and first.shape == (8,)
    np.testing.assert_array_equal(first, [1.0, -1.0, 0.5, -0.5, 1.0, -1.0, 0.0, 1.0])
    assert second[7] == 0.0  # 0.5 is not above the threshold
    assert third[7] == 0.0
    np.testing.assert_array_equal(executor.last_query.chunk, chunk)  # raw chunk kept for logs


def test_accepts_ricl_query_actions_and_read_only_arrays() -> None:
    chunk = open_chunk(0)
    chunk.setflags(write=False)  # what client.wire decodes
    executor = ChunkExecutor(ScriptedPolicy([chunk], key="query_actions"))
    action = executor.act({})
    action[0] = 5.0  # the returned action is the caller's to modify
    assert chunk[0, 0] == 0.0


def test_reset_forgets_chunk_grasp_and_log() -> None:
    policy = ScriptedPolicy([open_chunk(0, gripper_last=1.0), open_chunk(1)])
    executor = ChunkExecutor(policy)
    executor.act({})
    assert executor.grasped
    executor.reset()
    assert policy.resets == 1 and not executor.grasped and executor.num_queries == 0
    executor.act({})
    assert executor.num_queries == 1 and executor.queries[0].executed == 3


def test_query_log_carries_latency_and_full_result() -> None:
    executor = ChunkExecutor(ScriptedPolicy([open_chunk(0)]))
    executor.act({})
    query = executor.last_query
    assert query is not None and query.latency_ms >= 0 and query.step == 0
    assert query.result["server_timing"] == {"infer_ms": 1}


def test_short_chunk_executes_what_there_is() -> None:
    executor = ChunkExecutor(ScriptedPolicy([np.zeros((2, 8), np.float32)] * 2))
    for _ in range(3):
        executor.act({})
    assert [q.executed for q in executor.queries] == [2, 2]


@pytest.mark.parametrize(
    ("result", "message"),
    [
        ({"chunk": np.zeros((15, 8))}, "no 'actions' or 'query_actions'"),
        ({"actions": np.zeros((15, 7))}, r"shape \(H, 8\)"),
        ({"actions": np.full((15, 8), np.nan)}, "NaN"),
    ],
)
def test_bad_replies_fail_loudly(result: dict, message: str) -> None:
    with pytest.raises((KeyError, ValueError), match=message):
        chunk_from_result(result)


def test_postprocess_does_not_modify_its_input() -> None:
    action = np.array([2, 0, 0, 0, 0, 0, 0, 0.7], np.float32)
    postprocess_action(action)
    assert action[0] == 2.0 and action[7] == pytest.approx(0.7)


def test_the_state_schedule_runs_8_only_while_the_gripper_holds_something() -> None:
    closing = open_chunk(0)
    closing[-1, 7] = 1.0  # would latch RICL's chunk schedule at once
    executor = ChunkExecutor(ScriptedPolicy([closing] * 3), schedule="state")
    observations = [{"observation/state": np.array([0] * 7 + [g], np.float32)} for g in (0, 0.5, 0)]
    executed = []
    for obs in observations:
        executor.act(obs)  # one query per observation: the chunk's first action
        executed.append(executor.last_query.executed)
        executor._pending.clear()
    assert executed == [3, 8, 3]  # open, holding (closure 0.5), released again
    with pytest.raises(ValueError, match="schedule"):
        ChunkExecutor(ScriptedPolicy([closing]), schedule="sometimes")
