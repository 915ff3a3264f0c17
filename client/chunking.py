"""RICL's deploy schedule: one policy query per few control steps, one action per step.

The policy predicts a 15x8 chunk. Before a grasp, execute the first 3 actions and
query again; after it, 8. When "after a grasp" begins is the schedule:

* ``"chunk"`` (RICL's DROID client): once a received chunk's last action closes the
  gripper (> 0.9), 8 actions of every chunk from then on. The chunk that predicts
  the close arrives while the fingers are still open, so 8 open-loop steps may run
  over the last centimetres of the approach.
* ``"state"``: per query, 8 while the observed gripper is closed on something
  (closure >= 0.3; holding an object reads ~0.5, open 0), else 3, so the approach
  stays closed-loop and a second grasp (a two-stage task) starts from 3 again.

Each executed action is clipped to [-1, 1] and its gripper binarised at 0.5, as
RICL's DROID client does.

    executor = ChunkExecutor(WebsocketPolicy(url))
    executor.reset()
    while not done:
        robot.apply(executor.act(robot.observation()))

``ChunkExecutor`` waits for every reply: the robot stands still for a round trip each
query. ``AsyncChunkExecutor`` asks for the next chunk in the background while it still
executes the current one (see its docstring for when, and how the overlap is merged).
"""

from __future__ import annotations

import math
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from client.schema import ACTION_DIM, CONTROL_HZ, GRIPPER_INDEX, STATE

ACTION_KEYS = ("actions", "query_actions")
SCHEDULES = ("chunk", "state")
HOLDING_CLOSURE = 0.3  # observed gripper closure above which the hand holds something
GRIPPER_THRESHOLD = 0.5  # a gripper command above it closes the gripper


class Policy(Protocol):
    """What a ChunkExecutor needs: openpi's two-method policy interface."""

    def infer(self, obs: dict) -> dict: ...

    def reset(self) -> None: ...


@dataclass
class ChunkQuery:
    """One policy query, for a robot loop to log."""

    step: int  # control step whose observation was sent (the chunk's action 0 is for it)
    chunk: np.ndarray  # (H, 8) float32 as received, before clipping
    executed: int  # how many of its actions are (to be) executed
    grasped: bool  # whether the grasp schedule was in force for this chunk
    latency_ms: float  # wall time of policy.infer()
    result: dict[str, Any] = field(repr=False)  # the full reply (server_timing, neighbours...)
    # AsyncChunkExecutor: the step its first executed action ran at (step + the actions
    # that were already in the past when it arrived); the same as step when synchronous
    started: int | None = None


def chunk_from_result(result: dict) -> np.ndarray:
    """The (H, 8) action chunk of a reply, from ``actions`` or RICL's ``query_actions``."""
    for key in ACTION_KEYS:
        if key in result:
            chunk = np.asarray(result[key], dtype=np.float32)
            break
    else:
        raise KeyError(f"the reply has no 'actions' or 'query_actions'; its keys: {sorted(result)}")
    if chunk.ndim != 2 or chunk.shape[1] != ACTION_DIM or chunk.shape[0] == 0:
        raise ValueError(f"the action chunk must have shape (H, {ACTION_DIM}), got {chunk.shape}")
    if not np.isfinite(chunk).all():
        raise ValueError("the action chunk contains NaN or infinity")
    return chunk


def postprocess_action(
    action: np.ndarray, gripper_threshold: float = GRIPPER_THRESHOLD
) -> np.ndarray:
    """Clip every dimension to [-1, 1] and binarise the gripper (1 closed, 0 open)."""
    action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
    action[GRIPPER_INDEX] = 1.0 if action[GRIPPER_INDEX] > gripper_threshold else 0.0
    return action


def first_close(gripper: np.ndarray, threshold: float = GRIPPER_THRESHOLD) -> int:
    """Index of the first gripper command in ``gripper`` (T,) that closes it, as
    postprocess_action binarises; len(gripper) if none does."""
    closes = np.flatnonzero(np.asarray(gripper) > threshold)
    return int(closes[0]) if len(closes) else len(gripper)


class ChunkExecutor:
    """Turns a chunk-predicting policy into one (8,) action per control step."""

    def __init__(
        self,
        policy: Policy,
        steps_before_grasp: int = 3,
        steps_after_grasp: int = 8,
        grasp_threshold: float = 0.9,
        gripper_threshold: float = GRIPPER_THRESHOLD,
        schedule: str = "chunk",
    ) -> None:
        if steps_before_grasp < 1 or steps_after_grasp < 1:
            raise ValueError("steps_before_grasp and steps_after_grasp must be >= 1")
        if schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {schedule!r}; use one of {SCHEDULES}")
        self.schedule = schedule
        self.policy = policy
        self.steps_before_grasp = steps_before_grasp
        self.steps_after_grasp = steps_after_grasp
        self.grasp_threshold = grasp_threshold
        self.gripper_threshold = gripper_threshold
        self.queries: list[ChunkQuery] = []
        self._pending: deque[np.ndarray] = deque()
        self.grasped = False
        self.step = 0
        self.waits = 0  # act() calls that had no action ready and waited for a reply

    @property
    def num_queries(self) -> int:
        return len(self.queries)

    @property
    def last_query(self) -> ChunkQuery | None:
        return self.queries[-1] if self.queries else None

    def reset(self) -> None:
        """Start a new episode: forget the chunk in flight, the grasp and the log."""
        self.policy.reset()
        self._pending.clear()
        self.queries = []
        self.grasped = False
        self.step = 0
        self.waits = 0

    def act(self, obs: dict) -> np.ndarray:
        """The (8,) float32 action to execute now; queries the policy when the chunk is used up."""
        if not self._pending:
            self.waits += 1
            result, latency_ms = timed_infer(self.policy, obs)
            query = self._received(obs, self.step, result, latency_ms)
            query.executed = min(self.actions_per_chunk, len(query.chunk))
            self._pending.extend(query.chunk[: query.executed])
        self.step += 1
        return postprocess_action(self._pending.popleft(), self.gripper_threshold)

    @property
    def actions_per_chunk(self) -> int:
        """What the schedule executes of a chunk now: 3 before the grasp, 8 after."""
        return self.steps_after_grasp if self.grasped else self.steps_before_grasp

    def _received(self, obs: dict, step: int, result: dict, latency_ms: float) -> ChunkQuery:
        """Log a reply to the observation of ``step`` and update the grasp schedule."""
        chunk = chunk_from_result(result)
        if self.schedule == "state":
            self.grasped = _observed_closure(obs) >= HOLDING_CLOSURE
        elif chunk[-1, GRIPPER_INDEX] > self.grasp_threshold:
            self.grasped = True
        query = ChunkQuery(step, chunk, 0, self.grasped, latency_ms, result, started=step)
        self.queries.append(query)
        return query


def timed_infer(policy: Policy, obs: dict) -> tuple[dict, float]:
    """policy.infer(obs) and its wall time in milliseconds."""
    start = time.perf_counter()
    result = policy.infer(obs)
    return result, (time.perf_counter() - start) * 1e3


def lead_steps(latency_ms: float, control_hz: float) -> int:
    """Control steps that pass during a round trip of ``latency_ms``."""
    return math.ceil(latency_ms / 1e3 * control_hz)


@dataclass
class _InFlight:
    step: int  # whose observation was sent
    obs: dict
    reply: Future[tuple[dict, float]]


class AsyncChunkExecutor(ChunkExecutor):
    """A ChunkExecutor that asks for the next chunk while it executes the current one.

    **When.** A chunk governs the schedule's 3 (or 8) steps from the step its observation
    was taken. The next query goes out, in a background thread, once the steps left in
    that window fall to the round trip in control steps (``lead_steps``: the slowest of
    the last ``recent`` round trips at ``control_hz``, or a fixed ``lead``), so its reply
    lands about when the window ends. One query is in flight at a time. If the reply is
    late, the robot runs on into the rest of the current chunk (up to its 15 actions)
    instead of waiting; it waits only when that is used up too (counted in ``waits``).
    When the round trip exceeds the window (3 steps = 200 ms at 15 Hz), queries go out
    back to back and each chunk is used from its arrival until the next one lands.

    **Merge: the newest chunk wins, aligned by time.** A reply to the observation of
    step s arriving at step c replaces everything still pending, and execution goes on
    from its action c - s (actions 0 .. c - s - 1 were meant for steps already executed).
    Not a blend: the newest chunk saw the freshest observation, and averaging two plans
    that disagree (round the object on the left or the right; close the gripper now or
    one step later, which binarisation turns into either) gives an action neither plan
    chose. The cost is a step change in the commanded velocity at the switch, small when
    consecutive chunks agree on the overlap, as they do along a demo being replayed.

    Observations are sent from another thread: do not modify one after ``act`` returns.
    """

    def __init__(
        self,
        policy: Policy,
        *args: Any,
        control_hz: float = CONTROL_HZ,
        lead: int | None = None,
        recent: int = 5,
        **kwargs: Any,
    ) -> None:
        super().__init__(policy, *args, **kwargs)
        if control_hz <= 0 or recent < 1 or (lead is not None and lead < 0):
            raise ValueError("control_hz must be > 0, recent >= 1 and lead >= 0")
        self.control_hz = control_hz
        self.lead = lead
        self.recent = recent
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-query")
        self._in_flight: _InFlight | None = None
        self._window_end = 0  # the step the chunk in force stops being the schedule's choice
        self._current: ChunkQuery | None = None

    def lead_steps(self) -> int:
        """How many steps before a window's end the next query goes out."""
        if self.lead is not None:
            return self.lead
        latencies = [q.latency_ms for q in self.queries[-self.recent :]]
        return lead_steps(max(latencies), self.control_hz) if latencies else 0

    def act(self, obs: dict) -> np.ndarray:
        self._collect(wait=False)
        if self._in_flight is None and (
            not self._pending or self._window_end - self.step <= self.lead_steps()
        ):
            self._send(obs)
        if not self._pending:
            self.waits += 1
            self._collect(wait=True)
        self.step += 1
        if self._current is not None:
            self._current.executed += 1
        return postprocess_action(self._pending.popleft(), self.gripper_threshold)

    def reset(self) -> None:
        """Start a new episode; a query still in flight is waited for and dropped."""
        if self._in_flight is not None:
            self._in_flight.reply.exception()  # wait; the old episode's reply is not wanted
            self._in_flight = None
        super().reset()
        self._window_end = 0
        self._current = None

    def close(self) -> None:
        self._worker.shutdown(wait=True)

    def _send(self, obs: dict) -> None:
        reply = self._worker.submit(timed_infer, self.policy, obs)
        self._in_flight = _InFlight(self.step, obs, reply)

    def _collect(self, wait: bool) -> None:
        """Merge the reply in flight if it has arrived (or, with ``wait``, once it does)."""
        flight = self._in_flight
        if flight is None or not (wait or flight.reply.done()):
            return
        self._in_flight = None
        result, latency_ms = flight.reply.result()  # re-raises the policy's error here
        query = self._received(flight.obs, flight.step, result, latency_ms)
        late = self.step - flight.step
        if late >= len(query.chunk) and self._pending:
            return  # all of it is in the past: keep running the chunk in force
        query.started = self.step
        self._current = query
        self._pending = deque(query.chunk[min(late, len(query.chunk) - 1) :])
        self._window_end = flight.step + self.actions_per_chunk


def _observed_closure(obs: dict) -> float:
    """The gripper closure the robot reports (0 open, 1 closed), from any key style."""
    for key in (STATE, "query_state"):
        if key in obs:
            return float(np.asarray(obs[key], dtype=np.float32).reshape(-1)[GRIPPER_INDEX])
    if "observation/gripper_position" in obs:  # openpi's DROID keys
        return float(np.asarray(obs["observation/gripper_position"]).reshape(-1)[0])
    raise KeyError("the state-based schedule needs the gripper in the observation's state")
