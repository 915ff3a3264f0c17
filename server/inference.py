"""Observation -> action chunk: resize, encode, retrieve, run the policy; off the event loop."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from retrieval_store.encoder import ImageEncoder, retrieval_embedding
from retrieval_store.images import resize_with_pad
from retrieval_store.store import RetrievalStore, TaskBuffer
from server.adapters import RICL_STYLE, Observation
from server.metrics import Metrics
from server.policies.base import Neighbour, Policy, Query


class TaskSelectionError(LookupError):
    """No task, or more than one, fits the request."""


@dataclass
class InferenceEngine:
    policy: Policy
    encoder: ImageEncoder
    store: RetrievalStore
    metrics: Metrics
    num_neighbours: int
    workers: int = 2

    def __post_init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="infer")

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def select_task(self, obs: Observation, task_param: str | None) -> TaskBuffer:
        """Task from ?task=, then the observation's `task` key, then its prompt."""
        if task_param and obs.task and task_param != obs.task:
            raise TaskSelectionError(
                f"the observation's task {obs.task!r} differs from the URL's task "
                f"{task_param!r}; send one or make them agree"
            )
        task_id = task_param or obs.task
        if task_id:
            return self.store.get(task_id)
        if obs.prompt:
            matches = self.store.find_by_prompt(obs.prompt)
            if len(matches) == 1:
                return self.store.get(matches[0])
            if len(matches) > 1:
                raise TaskSelectionError(
                    f"prompt {obs.prompt!r} matches several tasks {matches}; add ?task=<id>"
                )
        known = [(b.info.task_id, b.info.prompt) for b in self.store.buffers()]
        raise TaskSelectionError(
            "no task selected: add ?task=<id> to the URL, a 'task' key to the observation, or a "
            f"prompt equal to a task's prompt. Tasks (id, prompt): {known[:20]}"
        )

    async def infer(
        self, obs: Observation, task_param: str | None, transport: str
    ) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, self.infer_sync, obs, task_param, transport)

    def infer_sync(
        self, obs: Observation, task_param: str | None, transport: str
    ) -> dict[str, Any]:
        start = time.perf_counter()
        buffer = self.select_task(obs, task_param)
        size = self.encoder.image_size
        images = np.stack([resize_with_pad(image, size) for image in obs.images()])
        features = self.encoder.encode(images)  # (3, tokens, dim)
        encoded = time.perf_counter()
        neighbours = self._retrieve(buffer, features)
        retrieved = time.perf_counter()
        prompt = obs.prompt or buffer.info.prompt
        query = Query(features=features, state=obs.state, prompt=prompt)
        result = self.policy.infer_batch([query], [neighbours])[0]
        done = time.perf_counter()
        self.metrics.infer_seconds.labels(transport).observe(done - start)
        self.metrics.retrieval_seconds.observe(retrieved - encoded)
        return self._reply(
            obs,
            buffer,
            result.actions,
            result.info,
            neighbours,
            {
                "infer_ms": 1e3 * (done - start),
                "encode_ms": 1e3 * (encoded - start),
                "retrieval_ms": 1e3 * (retrieved - encoded),
                "policy_ms": 1e3 * (done - retrieved),
            },
        )

    def _retrieve(self, buffer: TaskBuffer, features: np.ndarray) -> list[Neighbour]:
        wanted = max(self.policy.num_neighbours, 0)
        if wanted == 0:
            return []
        if not buffer.demos:
            raise TaskSelectionError(
                f"task {buffer.info.task_id!r} has no demos yet; upload some with "
                f"POST /v1/tasks/{buffer.info.task_id}/demos"
            )
        k = max(wanted, self.num_neighbours)
        return buffer.query(retrieval_embedding(features[:1]), k)[0][:k]

    def _reply(
        self,
        obs: Observation,
        buffer: TaskBuffer,
        actions: np.ndarray,
        info: dict[str, Any],
        neighbours: list[Neighbour],
        timing: dict[str, float],
    ) -> dict[str, Any]:
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        reply: dict[str, Any] = {
            "actions": actions,
            "task": buffer.info.task_id,
            "policy": self.policy.name,
            "neighbours": [
                {"demo_id": n.demo_id, "step": n.step, "distance": n.distance} for n in neighbours
            ],
            "server_timing": timing,
            **info,
        }
        if obs.style == RICL_STYLE:
            reply["query_actions"] = actions
        if obs.warnings:
            reply["warnings"] = list(obs.warnings)
        return reply
