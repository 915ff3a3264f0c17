"""Test doubles: a tiny image encoder, synthetic demo folders in the collect layout, and
random network inputs.

For unit tests and smoke runs that must take seconds on a CPU; no weights needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from model.batch import pad_tokens
from model.data import ACTIONS_KEY, IMAGE_KEYS, STATE_KEY
from model.model import Context, RiclConfig


class TinyEncoder:
    """Satisfies ``retrieval_store.encoder.ImageEncoder``: 2x2 grid of colour statistics."""

    def __init__(self, image_size: int = 16) -> None:
        self.image_size = image_size
        self.tokens_per_image = 4
        self.token_dim = 8
        self.encoder_id = f"tiny-test-encoder@{image_size}"

    def encode(self, images: np.ndarray) -> np.ndarray:
        if images.ndim != 4 or images.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"expected (N, {self.image_size}, {self.image_size}, 3), got {images.shape}"
            )
        half = self.image_size // 2
        x = images.astype(np.float32) / 255.0
        tokens = []
        for rows in (slice(0, half), slice(half, None)):
            for cols in (slice(0, half), slice(half, None)):
                cell = x[:, rows, cols]
                mean, std = cell.mean(axis=(1, 2)), cell.std(axis=(1, 2))
                gray = cell.mean(axis=3)
                extra = np.stack([gray.max(axis=(1, 2)), gray.min(axis=(1, 2))], axis=1)
                tokens.append(np.concatenate([mean, std, extra], axis=1))
        return np.stack(tokens, axis=1).astype(np.float32)


def synthetic_actions(task: int, steps: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth joint velocities (task-specific frequencies) + a gripper that closes midway."""
    t = np.arange(steps)[:, None] / 15.0
    freq = 0.1 + 0.05 * task + 0.02 * np.arange(7)[None]
    phase = rng.uniform(-0.3, 0.3)
    velocities = 0.5 * np.sin(2 * np.pi * freq * t + phase + task + np.arange(7)[None])
    gripper = (np.arange(steps) >= steps // 2).astype(np.float32)[:, None]
    return np.concatenate([velocities, gripper], axis=1).astype(np.float32)


def synthetic_images(
    task: int, steps: int, size: int, rng: np.random.Generator, camera: int
) -> np.ndarray:
    """A coloured square moving with the step: images say where in the task a step is."""
    background = 40 + 30 * camera + int(rng.integers(0, 25))  # demos differ a little
    images = np.full((steps, size, size, 3), background, dtype=np.uint8)
    offset = int(rng.integers(0, size // 4))
    colour = np.array([(70 * task) % 256, 200 - 20 * camera, 120], dtype=np.uint8)
    side = max(3, size // 5)
    for t in range(steps):
        x = int((size - side) * t / max(1, steps - 1))
        y = int((size - side) * (0.2 + 0.6 * ((task + camera) % 3) / 2)) + offset
        images[t, y : y + side, x : x + side] = colour
    return images


def write_synthetic_demos(
    root: str | Path,
    tasks: int = 2,
    demos_per_task: int = 3,
    steps: int = 20,
    image_size: int = 32,
    seed: int = 0,
) -> Path:
    """DIR/<task_id>/task.json + demo_*.npz, the layout ``sim_client.collect`` writes."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    for task in range(tasks):
        task_id = f"task-{task}"
        task_dir = root / task_id
        task_dir.mkdir(parents=True, exist_ok=True)
        prompt = f"move the {['red', 'blue', 'green', 'yellow'][task % 4]} block {task}"
        (task_dir / "task.json").write_text(
            json.dumps({"task_id": task_id, "prompt": prompt, "description": "synthetic"})
        )
        for demo in range(demos_per_task):
            length = steps + int(rng.integers(-2, 3))
            actions = synthetic_actions(task, length, rng)
            state = np.concatenate(
                [np.cumsum(actions[:, :7], axis=0) / 15.0, actions[:, 7:]], axis=1
            ).astype(np.float32)
            arrays = {
                key: synthetic_images(task, length, image_size, rng, camera)
                for camera, key in enumerate(IMAGE_KEYS)
            }
            arrays[STATE_KEY] = state
            arrays[ACTIONS_KEY] = actions
            np.savez_compressed(task_dir / f"demo_{demo:04d}.npz", **arrays)
    return root


def random_context(
    config: RiclConfig,
    rng: np.random.Generator,
    batch: int,
    query_tokens: list[list[int]] | None = None,
) -> Context:
    """Random inputs of the right shapes; the query's actions are BOS + ``query_tokens[i]``
    (PAD-padded), or just BOS."""
    k, side = config.num_neighbours, config.image_size
    rows = (
        [[config.bos_id, *t] for t in query_tokens] if query_tokens else [[config.bos_id]] * batch
    )
    return Context(
        query_images=torch.from_numpy(
            rng.integers(0, 256, (batch, config.cameras, side, side, 3), dtype=np.uint8)
        ),
        neighbour_features=torch.from_numpy(
            rng.normal(size=(batch, k, config.cameras, config.feature_dim)).astype(np.float32)
        ),
        prompts=torch.from_numpy(
            rng.normal(size=(batch, k + 1, config.prompt_dim)).astype(np.float32)
        ),
        states=torch.from_numpy(
            rng.uniform(-1, 1, (batch, k + 1, config.state_dim)).astype(np.float32)
        ),
        neighbour_chunks=torch.from_numpy(
            rng.uniform(-1, 1, (batch, k, config.horizon, config.action_dim)).astype(np.float32)
        ),
        query_actions=pad_tokens(rows, max(len(r) for r in rows), config.pad_id),
    )
