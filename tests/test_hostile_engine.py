"""Issue 16, item 1: one robot's bad query never fails its batchmates.

Every outcome is per job: an image shape that defeated the resize, an encoder or
policy that raises on one query, a run_batch that miscounts its outcomes. No
sleeps order anything here: run_batch is called directly, the batcher with a
generous does-not-hang timeout.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from conftest import make_demo, observation_from
from fastapi.testclient import TestClient
from test_store import CountingEncoder, as_demo

from client import schema
from client.wire import packb, unpackb
from retrieval_store.images import resize_batch_with_pad, resize_with_pad
from retrieval_store.store import RetrievalStore
from server.adapters import parse_observation
from server.batching import Batcher
from server.inference import InferenceEngine, Job
from server.metrics import Metrics
from server.policies import RetrieveAndPlay
from server.policies.base import Neighbour, PolicyResult, Query

MSGPACK = {"content-type": "application/msgpack"}
POISON = 7.0  # a state whose first joint is this makes the test policy raise
SIDES = (8, 9, 15, 16, 17, 31, 100, 223, 224, 225, 447, 448, 449, 1000, 2047, 2048)


class PoisonedPolicy(RetrieveAndPlay):
    """Retrieve-and-play that raises, for the whole batch, when any query is poisoned."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[int] = []

    def infer_batch(
        self, queries: list[Query], neighbours: list[list[Neighbour]]
    ) -> list[PolicyResult]:
        self.calls.append(len(queries))
        if any(q.state[0] == POISON for q in queries):
            raise ValueError("poisoned query")
        return super().infer_batch(queries, neighbours)


class FailsOnWhite(CountingEncoder):
    """An encoder that raises for the whole batch when any image is all white."""

    def encode(self, images: np.ndarray) -> np.ndarray:
        if any((image == 255).all() for image in images):
            raise RuntimeError("encoder cannot take a white frame")
        return super().encode(images)


def observation(top: np.ndarray | None = None, first_joint: float = 0.0) -> dict:
    image = np.full((32, 32, 3), 100, np.uint8)
    state = np.zeros(8, np.float32)
    state[0] = first_joint
    return {
        schema.TOP_IMAGE: image if top is None else top,
        schema.SIDE_IMAGE: image,
        schema.WRIST_IMAGE: image,
        schema.STATE: state,
    }


@pytest.fixture
def store(tmp_path: Path) -> RetrievalStore:
    store = RetrievalStore(tmp_path, FailsOnWhite())
    store.load()
    store.put_task("t", "p")
    store.add_demo("t", as_demo(make_demo(steps=5, size=32)))
    return store


def engine_over(store: RetrievalStore, policy: RetrieveAndPlay | None = None) -> InferenceEngine:
    return InferenceEngine(policy or PoisonedPolicy(), store.encoder, store, Metrics(), 4)


def jobs(engine: InferenceEngine, observations: list[dict]) -> list[Job]:
    return [engine.prepare(parse_observation(obs), "t", "test") for obs in observations]


def test_resize_takes_every_accepted_shape() -> None:
    for h in SIDES:
        for w in SIDES:
            for size in (32, 64, 224):
                out = resize_with_pad(np.full((h, w, 3), 200, np.uint8), size)
                assert out.shape == (size, size, 3), (h, w, size)
                assert out.max() == 200, (h, w, size)  # the image is in there, not only padding


def test_thin_frames_resize_in_a_batch() -> None:
    frames = np.full((2, 8, 2048, 3), 50, np.uint8)
    assert resize_batch_with_pad(frames, 224).shape == (2, 224, 224, 3)


def test_a_policy_error_fails_only_its_own_query(store: RetrievalStore) -> None:
    policy = PoisonedPolicy()
    engine = engine_over(store, policy)
    batch = jobs(engine, [observation(), observation(first_joint=POISON), observation()])
    outcomes = engine.run_batch(batch)
    engine.close()
    assert isinstance(outcomes[1], ValueError)
    for outcome in (outcomes[0], outcomes[2]):
        assert isinstance(outcome, dict)
        assert outcome["actions"].shape == (15, 8)
    assert policy.calls[0] == 3  # one forward pass first; singles only to find the culprit


def test_an_encoder_error_fails_only_its_own_query(store: RetrievalStore) -> None:
    engine = engine_over(store)
    white = np.full((32, 32, 3), 255, np.uint8)
    outcomes = engine.run_batch(jobs(engine, [observation(top=white), observation()]))
    engine.close()
    assert isinstance(outcomes[0], RuntimeError)
    assert isinstance(outcomes[1], dict)


def test_a_thin_top_image_is_answered_beside_its_batchmates(store: RetrievalStore) -> None:
    engine = engine_over(store)
    thin = np.full((8, 2048, 3), 90, np.uint8)
    outcomes = engine.run_batch(jobs(engine, [observation(), observation(top=thin)]))
    engine.close()
    assert all(isinstance(o, dict) for o in outcomes), outcomes


def test_batcher_answers_every_waiter_when_run_batch_miscounts() -> None:
    batcher: Batcher[int, int] = Batcher(lambda jobs: [], max_batch=8, workers=1)

    async def scenario() -> list:
        waiters = [asyncio.ensure_future(batcher.submit(i)) for i in range(3)]
        return await asyncio.wait_for(asyncio.gather(*waiters, return_exceptions=True), 30)

    outcomes = asyncio.run(scenario())
    batcher.close()
    assert all(isinstance(o, RuntimeError) and "0 outcomes for" in str(o) for o in outcomes)


def test_batcher_delivers_each_outcome_to_its_own_waiter() -> None:
    def run(jobs: list[int]) -> list[int | BaseException]:
        return [ValueError(f"bad {j}") if j % 2 else j * 10 for j in jobs]

    batcher: Batcher[int, int] = Batcher(run, max_batch=8, workers=1)

    async def scenario() -> list:
        waiters = [batcher.submit(i) for i in range(6)]
        return await asyncio.wait_for(asyncio.gather(*waiters, return_exceptions=True), 30)

    outcomes = asyncio.run(scenario())
    batcher.close()
    assert outcomes[0::2] == [0, 20, 40]
    assert [str(o) for o in outcomes[1::2]] == ["bad 1", "bad 3", "bad 5"]


def thin_demo() -> dict:
    demo = make_demo(steps=4, size=32)
    demo[schema.SIDE_IMAGE] = np.full((4, 8, 2048, 3), 70, np.uint8)
    demo[schema.TOP_IMAGE] = np.full((4, 2048, 8, 3), 70, np.uint8)
    return demo


def test_thin_images_upload_and_infer(client: TestClient) -> None:
    client.put("/v1/tasks/thin", json={"prompt": "thin"})
    response = client.post("/v1/tasks/thin/demos", content=packb(thin_demo()), headers=MSGPACK)
    assert response.status_code == 201, response.text
    obs = observation_from(thin_demo(), 1)
    with client.websocket_connect("/infer?task=thin") as ws:
        ws.receive_bytes()
        ws.send_bytes(packb(obs))
        assert unpackb(ws.receive_bytes())["actions"].shape == (15, 8)
