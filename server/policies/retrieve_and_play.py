"""The paper's 1-NN baseline: play back the nearest demo step's action chunk."""

from __future__ import annotations

from typing import Any

from server.policies.base import Neighbour, PolicyResult, Query


class RetrieveAndPlay:
    name = "retrieve-and-play"
    num_neighbours = 1
    step_encoder = None
    index_finished = True
    state_weight = 0.0

    def __init__(self, horizon: int = 15) -> None:
        self.horizon = horizon

    def metadata(self) -> dict[str, Any]:
        return {"policy": self.name, "horizon": self.horizon, "num_neighbours": 1}

    def infer_batch(
        self, queries: list[Query], neighbours: list[list[Neighbour]]
    ) -> list[PolicyResult]:
        results = []
        for found in neighbours:
            if not found:
                raise ValueError("retrieve-and-play needs at least one demo step in the task")
            nearest = found[0]
            # No interpolation weight: nothing is interpolated, the neighbour is replayed.
            results.append(PolicyResult(actions=nearest.actions[: self.horizon].copy(), info={}))
        return results
