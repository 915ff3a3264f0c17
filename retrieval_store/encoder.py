"""What the store needs from an image encoder; implementations live in ``model/``."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ImageEncoder(Protocol):
    """A frozen image encoder giving a few feature tokens per image.

    ``encode`` takes (N, image_size, image_size, 3) uint8 images and returns
    (N, tokens_per_image, token_dim) float32 features. The retrieval embedding
    of a step is its top-camera features flattened (see ``retrieval_embedding``).
    """

    encoder_id: str
    image_size: int
    tokens_per_image: int
    token_dim: int

    def encode(self, images: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class StepEncoder(Protocol):
    """A policy's own per-step image features, cached with each stored demo.

    ``encode_steps`` takes the frames of the three cameras (each (T, H, W, 3) uint8, any
    size) and returns (T, cameras, dim) float16. Neighbours carry these, so a retrieved
    group costs the policy no image work at query time.
    """

    encoder_id: str

    def encode_steps(self, images: list[np.ndarray]) -> np.ndarray: ...


def retrieval_embedding(top_features: np.ndarray) -> np.ndarray:
    """(N, tokens, dim) top-camera features -> (N, tokens*dim) float32 for the L2 index."""
    return np.ascontiguousarray(top_features.reshape(len(top_features), -1), dtype=np.float32)
