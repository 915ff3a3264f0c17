"""Observation -> action chunk: resize, encode, retrieve, run the policy; off the event loop."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from retrieval_store.encoder import (
    ImageEncoder,
    embed_frames,
    retrieval_embedding,
    retrieval_frames,
)
from retrieval_store.images import resize_with_pad
from retrieval_store.store import RetrievalStore, TaskBuffer
from server.adapters import RICL_STYLE, Observation
from server.batching import Batcher
from server.metrics import Metrics
from server.policies.base import Neighbour, Policy, Query
from server.query_log import QueryLog

R = TypeVar("R")


class TaskSelectionError(LookupError):
    """No task, or more than one, fits the request."""


@dataclass(frozen=True)
class Job:
    obs: Observation
    buffer: TaskBuffer
    transport: str
    submitted: float


@dataclass
class InferenceEngine:
    policy: Policy
    encoder: ImageEncoder
    store: RetrievalStore
    metrics: Metrics
    num_neighbours: int
    workers: int = 2
    max_batch: int = 8
    batch_window_s: float = 0.002
    max_queue: int = 64
    query_log: QueryLog | None = None
    # > 0: retrieval ranks by image distance + this x the arm's joint distance (TaskBuffer.query)
    state_weight: float = 0.0

    def __post_init__(self) -> None:
        self.batcher: Batcher[Job, dict[str, Any]] = Batcher(
            self.run_batch, self.max_batch, self.batch_window_s, self.max_queue, self.workers
        )

    def close(self) -> None:
        self.batcher.close()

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

    def prepare(self, obs: Observation, task_param: str | None, transport: str) -> Job:
        """Everything that can refuse a request, done before it is queued."""
        buffer = self.select_task(obs, task_param)
        if self.policy.num_neighbours > 0 and not buffer.demos:
            raise TaskSelectionError(
                f"task {buffer.info.task_id!r} has no demos yet; upload some with "
                f"POST /v1/tasks/{buffer.info.task_id}/demos"
            )
        return Job(obs, buffer, transport, time.perf_counter())

    async def infer(
        self, obs: Observation, task_param: str | None, transport: str
    ) -> dict[str, Any]:
        job = self.prepare(obs, task_param, transport)
        reply = await self.batcher.submit(job)
        if self.query_log is not None and self.query_log.enabled:
            # Logged on the loop's next turn, once the caller has sent the reply: the
            # console's record (a thumbnail copy) stays off the robot's round trip.
            task = (job.buffer.info.task_id, job.buffer.info.incarnation)
            asyncio.get_running_loop().call_soon(
                self.query_log.record, task, transport, obs.top_image, reply
            )
        return reply

    def run_batch(self, jobs: list[Job]) -> list[dict[str, Any] | BaseException]:
        """One encoder call for the batch's retrieval images, one policy call for every query.

        Outcomes are per job, in order: a job that fails (an image its resize or the encoder
        cannot take, a policy error on its query) gets its own exception, and its batchmates
        are still answered. A batched call that raises is retried one job at a time to find
        which job it was."""
        start = time.perf_counter()
        errors: list[BaseException | None] = [None] * len(jobs)
        views = _each(errors, lambda i: self._resized_for_retrieval(jobs[i]))
        features = _together(
            errors, lambda live: self._retrieval_features([views[i] for i in live])
        )
        encoded = time.perf_counter()
        retrieval_ms = [0.0] * len(jobs)

        def retrieve(i: int) -> list[Neighbour]:
            found_at = time.perf_counter()
            found = self._retrieve(jobs[i].buffer, features[i], jobs[i].obs.state)
            retrieval_ms[i] = 1e3 * (time.perf_counter() - found_at)
            return found

        neighbours = _each(errors, retrieve)
        retrieved = time.perf_counter()
        results = _together(
            errors,
            lambda live: self.policy.infer_batch(
                [self._query(jobs[i], features[i]) for i in live], [neighbours[i] for i in live]
            ),
        )
        done = time.perf_counter()
        self.metrics.batch_size.observe(len(jobs))

        def reply(i: int) -> dict[str, Any]:
            job, result = jobs[i], results[i]
            self.metrics.infer_seconds.labels(job.transport).observe(done - start)
            self.metrics.retrieval_seconds.observe(retrieval_ms[i] / 1e3)
            timing = {
                "infer_ms": 1e3 * (done - start),
                "queue_ms": 1e3 * (start - job.submitted),
                "encode_ms": 1e3 * (encoded - start),
                "retrieval_ms": retrieval_ms[i],
                "policy_ms": 1e3 * (done - retrieved),
                "batch_size": len(jobs),
            }
            return self._reply(job, result.actions, result.info, neighbours[i], timing)

        replies = _each(errors, reply)
        return [replies[i] if error is None else error for i, error in enumerate(errors)]

    @staticmethod
    def _query(job: Job, features: np.ndarray) -> Query:
        return Query(
            features=features,
            state=job.obs.state,
            prompt=job.obs.prompt or job.buffer.info.prompt,
            images=job.obs.images(),
        )

    def _resized_for_retrieval(self, job: Job) -> dict[str, np.ndarray] | None:
        """The retrieval cameras' images (the top one's unless the encoder names others) at
        the encoder's size; none for a policy that retrieves nothing (the base VLA reads
        pixels through its own front end)."""
        if self.policy.num_neighbours <= 0:
            return None
        images = retrieval_frames(self.encoder, job.obs.images())
        return {c: resize_with_pad(image, self.encoder.image_size) for c, image in images.items()}

    def _retrieval_features(self, views: list[dict[str, np.ndarray] | None]) -> np.ndarray:
        """(jobs, tokens, dim) frozen features of the resized retrieval-camera images."""
        if self.policy.num_neighbours <= 0:
            return np.zeros((len(views), 0, 0), dtype=np.float32)
        cameras = views[0].keys()  # type: ignore[union-attr]
        batch = {c: np.stack([view[c] for view in views]) for c in cameras}  # type: ignore[index]
        return embed_frames(self.encoder, batch)

    def _retrieve(
        self, buffer: TaskBuffer, features: np.ndarray, state: np.ndarray
    ) -> list[Neighbour]:
        if self.policy.num_neighbours <= 0:
            return []
        k = max(self.policy.num_neighbours, self.num_neighbours)
        embedding = retrieval_embedding(features[None])
        return buffer.query(embedding, k, np.asarray(state)[None], self.state_weight)[0]

    def _reply(
        self,
        job: Job,
        actions: np.ndarray,
        info: dict[str, Any],
        neighbours: list[Neighbour],
        timing: dict[str, float],
    ) -> dict[str, Any]:
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        reply: dict[str, Any] = {
            "actions": actions,
            "task": job.buffer.info.task_id,
            "policy": self.policy.name,
            "neighbours": [
                {"demo_id": n.demo_id, "step": n.step, "distance": n.distance} for n in neighbours
            ],
            "server_timing": timing,
            **info,
        }
        if job.obs.style == RICL_STYLE:
            reply["query_actions"] = actions
        if job.obs.warnings:
            reply["warnings"] = list(job.obs.warnings)
        return reply


def _each(errors: list[BaseException | None], fn: Callable[[int], R]) -> list[R]:
    """fn(i) for every job i that has not failed yet; a job whose call raises fails alone."""
    out: list[Any] = [None] * len(errors)
    for i, error in enumerate(errors):
        if error is None:
            try:
                out[i] = fn(i)
            except Exception as exc:
                errors[i] = exc
    return out


def _together(
    errors: list[BaseException | None], fn: Callable[[list[int]], Sequence[R]]
) -> list[R]:
    """fn over every job not failed yet in one call (one forward pass); if that call raises,
    over each job alone, so that only the jobs whose own call raises fail."""
    live = [i for i, error in enumerate(errors) if error is None]
    out: list[Any] = [None] * len(errors)
    if not live:
        return out
    try:
        results = fn(live)
        if len(results) != len(live):
            raise RuntimeError(f"{len(results)} results for a batch of {len(live)}")
    except Exception as exc:
        if len(live) == 1:
            errors[live[0]] = exc
            return out
        return _each(errors, lambda i: fn([i])[0])
    for i, result in zip(live, results, strict=True):
        out[i] = result
    return out
