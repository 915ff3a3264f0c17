"""What the store needs from an image encoder; implementations live in ``model/``."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ImageEncoder(Protocol):
    """A frozen image encoder giving a few feature tokens per image.

    ``encode`` takes (N, image_size, image_size, 3) uint8 images and returns
    (N, tokens_per_image, token_dim) float32 features. The retrieval embedding
    of a step is its top-camera features flattened (see ``retrieval_embedding``);
    the model reads the features of all three cameras.
    """

    encoder_id: str
    image_size: int
    tokens_per_image: int
    token_dim: int

    def encode(self, images: np.ndarray) -> np.ndarray: ...


def retrieval_embedding(top_features: np.ndarray) -> np.ndarray:
    """(N, tokens, dim) top-camera features -> (N, tokens*dim) float32 for the L2 index."""
    return np.ascontiguousarray(top_features.reshape(len(top_features), -1), dtype=np.float32)
