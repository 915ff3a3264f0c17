"""Everything a request handler needs, built once at start-up and injected with Depends."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

import torch
from fastapi import Depends, Request, WebSocket

from client import schema
from model.encoders import make_encoder
from retrieval_store.encoder import ImageEncoder
from retrieval_store.store import RetrievalStore
from server.images import EncodedCache
from server.inference import InferenceEngine
from server.metrics import Metrics
from server.policies import Policy, make_policy
from server.query_log import QueryLog
from server.settings import Settings

log = logging.getLogger("ricl.server")
VERSION = "0.1.0"


@dataclass
class ServerState:
    settings: Settings
    encoder: ImageEncoder
    store: RetrievalStore
    policy: Policy
    engine: InferenceEngine
    metrics: Metrics
    api_keys: frozenset[str]
    # Demo uploads stored at once (RICL_MAX_CONCURRENT_UPLOADS); more get a 503.
    upload_slots: threading.Semaphore
    query_log: QueryLog
    image_cache: EncodedCache = field(default_factory=EncodedCache)  # demo frames, encoded

    def info(self) -> dict[str, Any]:
        """Model and server metadata: /v1/info and the websocket's first frame."""
        return {
            "server": "ricl-serve",
            "version": VERSION,
            **self.policy.metadata(),
            "policy": self.policy.name,
            "cameras": list(schema.CAMERAS),
            "image_size": self.encoder.image_size,
            "state_dim": schema.STATE_DIM,
            "action_dim": schema.ACTION_DIM,
            "horizon": self.policy.horizon,
            "num_neighbours": self.policy.num_neighbours,
            "encoder": self.encoder.encoder_id,
            "encoder_runtime": getattr(self.encoder, "runtime", "torch"),
            "index_finished_steps": self.store.index_finished,
            "retrieval_state_weight": self.engine.state_weight,
            "limits": self.settings.limits(),
            "batching": {
                "max_batch": self.settings.max_batch,
                "batch_window_ms": self.settings.batch_window_ms,
                "inference_workers": self.settings.inference_workers,
                "torch_threads": self.settings.torch_threads,
                "max_queue": self.settings.max_queue,
            },
            "query_log": self.query_log.per_task,
            "auth": bool(self.api_keys),
        }

    def refresh_gauges(self) -> None:
        buffers = list(self.store.buffers())
        self.metrics.tasks.set(len(buffers))
        self.metrics.demos.set(sum(len(b.demos) for b in buffers))
        self.metrics.queued.set(self.engine.batcher.queued())
        self.metrics.batches_running.set(self.engine.batcher.in_flight)

    def close(self) -> None:
        self.engine.close()


def build_state(settings: Settings) -> ServerState:
    # Each inference worker runs its own forward pass; on 2 cores, 2 workers x 1 thread
    # measured 2-100x faster under load than torch's default of one thread per core each.
    torch.set_num_threads(settings.torch_threads)
    policy, encoder_spec = make_policy(settings)
    encoder = make_encoder(encoder_spec, runtime=settings.encoder_runtime)
    store = RetrievalStore(
        settings.data_dir,
        encoder,
        horizon=policy.horizon,
        max_tasks=settings.max_tasks,
        policy_encoder=policy.step_encoder,
        index_finished=(
            policy.index_finished
            if settings.index_finished_steps is None
            else settings.index_finished_steps
        ),
    )
    store.load()
    metrics = Metrics()
    query_log = QueryLog(settings.query_log)
    engine = InferenceEngine(
        policy,
        encoder,
        store,
        metrics,
        settings.num_neighbours,
        workers=settings.inference_workers,
        max_batch=settings.max_batch,
        batch_window_s=settings.batch_window_ms / 1e3,
        max_queue=settings.max_queue,
        query_log=query_log,
        state_weight=(
            policy.state_weight
            if settings.retrieval_state_weight is None
            else settings.retrieval_state_weight
        ),
    )
    state = ServerState(
        settings,
        encoder,
        store,
        policy,
        engine,
        metrics,
        settings.keys(),
        threading.BoundedSemaphore(settings.max_concurrent_uploads),
        query_log,
    )
    state.refresh_gauges()
    log.info(
        "serving policy %s with encoder %s; %d tasks in %s",
        policy.name,
        encoder.encoder_id,
        len(store.task_ids()),
        settings.data_dir,
    )
    return state


def get_state(request: Request) -> ServerState:
    return request.app.state.ricl


def get_ws_state(websocket: WebSocket) -> ServerState:
    return websocket.app.state.ricl


StateDep = Annotated[ServerState, Depends(get_state)]
