"""The one policy contract every policy (retrieve-and-play, RICL, base VLA) implements.

The server turns an observation into a ``Query`` (encoded images, state, prompt),
retrieves ``num_neighbours`` neighbours from the task's buffer when the policy
wants them, and calls ``infer_batch`` off the event loop. Policies are pure
compute: no I/O, no knowledge of tasks, sockets or HTTP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from retrieval_store.encoder import StepEncoder
from retrieval_store.store import Neighbour

__all__ = ["Neighbour", "Policy", "PolicyResult", "Query"]


@dataclass(frozen=True)
class Query:
    features: np.ndarray  # (tokens, dim) float32: the top camera's retrieval features
    state: np.ndarray  # (8,) float32
    prompt: str
    images: tuple[np.ndarray, ...] = ()  # (H, W, 3) uint8 frames: top, side, wrist


@dataclass
class PolicyResult:
    actions: np.ndarray  # (horizon, 8) float32
    info: dict[str, Any] = field(default_factory=dict)  # scalars and lists only (see wire docs)


class Policy(Protocol):
    name: str
    num_neighbours: int  # 0: the policy never looks at a task's demos
    horizon: int
    # The per-step features a stored demo keeps for this policy's retrieved groups; None:
    # the policy reads none (retrieve-and-play, the base VLA).
    step_encoder: StepEncoder | None
    # Whether retrieval for it may pick demos' steps after their last release: as its
    # checkpoint says (serve_index_finished, else its training retrieval;
    # RICL_INDEX_FINISHED_STEPS overrides).
    index_finished: bool
    # > 0: retrieval for it ranks by image distance + this x the arm's joint distance, as its
    # checkpoint says (serve_state_weight; RICL_RETRIEVAL_STATE_WEIGHT overrides)
    state_weight: float

    def metadata(self) -> dict[str, Any]:
        """What /v1/info and the websocket metadata frame say about this policy."""
        ...

    def infer_batch(
        self, queries: list[Query], neighbours: list[list[Neighbour]]
    ) -> list[PolicyResult]:
        """One result per query; neighbours[i] are query i's, nearest first."""
        ...
