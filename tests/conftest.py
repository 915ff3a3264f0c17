"""Shared fixtures: synthetic demos and an app over a temporary data directory."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings

from client import schema
from server.app import create_app
from server.settings import Settings

# The real EfficientNet-Lite0 at a small input size keeps tests fast.
TEST_ENCODER = "efficientnet-lite0@64"
# No app built by a test (nor a server process it starts) binds the gRPC default port:
# tests run in parallel. tests/test_grpc_*.py ask for a free port of their own.
os.environ["RICL_GRPC_PORT"] = "0"


def fuzz_settings(
    max_examples: int,
    suppress: tuple[HealthCheck, ...] = (HealthCheck.too_slow, HealthCheck.data_too_large),
) -> hypothesis_settings:
    """Bounded, reproducible hypothesis runs: the same examples on every machine."""
    return hypothesis_settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(suppress),
    )


def make_demo(steps: int = 12, size: int = 48, seed: int = 0) -> dict[str, np.ndarray]:
    """A synthetic episode whose frames differ step to step (so retrieval has signal)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (3, size, size, 3), dtype=np.uint8)
    ramp = np.linspace(0, 120, steps).astype(np.uint8)[:, None, None, None]
    frames = [(base[c][None] // 2 + ramp).astype(np.uint8) for c in range(3)]
    actions = rng.uniform(-0.5, 0.5, (steps, 8)).astype(np.float32)
    actions[:, 7] = (np.arange(steps) > steps // 2).astype(np.float32)
    return {
        schema.TOP_IMAGE: frames[0],
        schema.SIDE_IMAGE: frames[1],
        schema.WRIST_IMAGE: frames[2],
        schema.STATE: rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        schema.ACTIONS: actions,
    }


def observation_from(demo: dict[str, np.ndarray], step: int, prompt: str = "") -> dict:
    obs = {key: demo[key][step] for key in schema.IMAGE_KEYS}
    obs[schema.STATE] = demo[schema.STATE][step]
    if prompt:
        obs[schema.PROMPT] = prompt
    return obs


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the test: the CPUs are shared, oversubscription costs 5x here."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data", policy="retrieve-and-play", encoder=TEST_ENCODER)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as test_client:
        yield test_client


Forward = Callable[[httpx.Request], httpx.Response]


def served_by(test_client: TestClient, wrap: Callable[[Forward], Forward] | None = None):  # type: ignore[no-untyped-def]
    """An httpx transport that serves a RestClient's requests with the app behind
    ``test_client``; ``wrap`` may tamper with the exchange (drop an answer, say)."""

    def forward(request: httpx.Request) -> httpx.Response:
        answer = test_client.request(
            request.method, request.url.path, content=request.read(), headers=request.headers
        )
        return httpx.Response(answer.status_code, headers=answer.headers, content=answer.content)

    return httpx.MockTransport(wrap(forward) if wrap else forward)
