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
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from client.schema import ACTION_DIM, GRIPPER_INDEX, STATE

ACTION_KEYS = ("actions", "query_actions")
SCHEDULES = ("chunk", "state")
HOLDING_CLOSURE = 0.3  # observed gripper closure above which the hand holds something


class Policy(Protocol):
    """What a ChunkExecutor needs: openpi's two-method policy interface."""

    def infer(self, obs: dict) -> dict: ...

    def reset(self) -> None: ...


@dataclass
class ChunkQuery:
    """One policy query, for a robot loop to log."""

    step: int  # control step at which the chunk was requested
    chunk: np.ndarray  # (H, 8) float32 as received, before clipping
    executed: int  # how many of its actions are (to be) executed
    grasped: bool  # whether the grasp schedule was in force for this chunk
    latency_ms: float  # wall time of policy.infer()
    result: dict[str, Any] = field(repr=False)  # the full reply (server_timing, neighbours...)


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


def postprocess_action(action: np.ndarray, gripper_threshold: float = 0.5) -> np.ndarray:
    """Clip every dimension to [-1, 1] and binarise the gripper (1 closed, 0 open)."""
    action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
    action[GRIPPER_INDEX] = 1.0 if action[GRIPPER_INDEX] > gripper_threshold else 0.0
    return action


class ChunkExecutor:
    """Turns a chunk-predicting policy into one (8,) action per control step."""

    def __init__(
        self,
        policy: Policy,
        steps_before_grasp: int = 3,
        steps_after_grasp: int = 8,
        grasp_threshold: float = 0.9,
        gripper_threshold: float = 0.5,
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

    def act(self, obs: dict) -> np.ndarray:
        """The (8,) float32 action to execute now; queries the policy when the chunk is used up."""
        if not self._pending:
            self._query(obs)
        self.step += 1
        return postprocess_action(self._pending.popleft(), self.gripper_threshold)

    def _query(self, obs: dict) -> None:
        start = time.perf_counter()
        result = self.policy.infer(obs)
        latency_ms = (time.perf_counter() - start) * 1e3
        chunk = chunk_from_result(result)
        if self.schedule == "state":
            self.grasped = _observed_closure(obs) >= HOLDING_CLOSURE
        elif chunk[-1, GRIPPER_INDEX] > self.grasp_threshold:
            self.grasped = True
        wanted = self.steps_after_grasp if self.grasped else self.steps_before_grasp
        executed = min(wanted, len(chunk))
        self._pending.extend(chunk[:executed])
        self.queries.append(
            ChunkQuery(self.step, chunk, executed, self.grasped, latency_ms, result)
        )


def _observed_closure(obs: dict) -> float:
    """The gripper closure the robot reports (0 open, 1 closed), from any key style."""
    for key in (STATE, "query_state"):
        if key in obs:
            return float(np.asarray(obs[key], dtype=np.float32).reshape(-1)[GRIPPER_INDEX])
    if "observation/gripper_position" in obs:  # openpi's DROID keys
        return float(np.asarray(obs["observation/gripper_position"]).reshape(-1)[0])
    raise KeyError("the state-based schedule needs the gripper in the observation's state")
