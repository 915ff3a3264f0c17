"""What the store needs from an image encoder; implementations live in ``model/``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from client.schema import CAMERAS


@runtime_checkable
class ImageEncoder(Protocol):
    """A frozen image encoder giving a few feature tokens per image.

    ``encode`` takes (N, image_size, image_size, 3) uint8 images and returns
    (N, tokens_per_image, token_dim) float32 features. The retrieval embedding of a
    step is its features of one camera flattened (see ``retrieval_embedding``): the top
    camera's, as RICL's, unless the encoder names another in a ``camera`` attribute
    (``retrieval_camera``), or of several cameras where it names them in ``cameras`` and
    embeds them with ``encode_cameras`` (``embed_frames``).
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
    size) and the demo's (T, 8) actions, and returns (T, cameras, dim) float16. Neighbours
    carry these, so a retrieved group costs the policy no image work at query time. The
    actions are there for features that depend on what the demo does (the object cue reads
    what its gripper first closes on: model.cue).
    """

    encoder_id: str

    def encode_steps(self, images: list[np.ndarray], actions: np.ndarray) -> np.ndarray: ...


RETRIEVAL_CAMERA = "top"  # RICL's: DINOv2 on the exterior camera


def retrieval_camera(encoder: ImageEncoder) -> str:
    """The camera whose frames ``encoder`` embeds for retrieval."""
    return getattr(encoder, "camera", RETRIEVAL_CAMERA)


def retrieval_cameras(encoder: ImageEncoder) -> tuple[str, ...]:
    """Every camera whose frames ``encoder`` embeds: one, or a composite encoder's
    ``cameras`` (model.encoders.CompositeEncoder)."""
    return tuple(getattr(encoder, "cameras", ())) or (retrieval_camera(encoder),)


def retrieval_frames(
    encoder: ImageEncoder, frames: list[np.ndarray] | tuple
) -> dict[str, np.ndarray]:
    """Of a step's (or demo's) frames in CAMERAS order, the ones ``encoder`` embeds, by
    camera."""
    return {camera: frames[CAMERAS.index(camera)] for camera in retrieval_cameras(encoder)}


def embed_frames(encoder: ImageEncoder, frames: dict[str, np.ndarray]) -> np.ndarray:
    """(N, tokens, dim) retrieval features of N steps; ``frames`` maps each of
    ``retrieval_cameras(encoder)`` to its (N, image_size, image_size, 3) uint8 frames."""
    encode_cameras = getattr(encoder, "encode_cameras", None)
    if encode_cameras is not None:
        return encode_cameras(frames)
    return encoder.encode(frames[retrieval_camera(encoder)])


def embed_in_batches(
    encoder: ImageEncoder,
    frames: dict[str, np.ndarray],
    batch: int,
    done: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """``embed_frames`` over ``batch`` steps at a time -> (T, tokens, dim) float16, as the
    store keeps them; ``done(steps_embedded, steps)`` after each batch."""
    steps = len(next(iter(frames.values())))
    out = np.empty((steps, encoder.tokens_per_image, encoder.token_dim), dtype=np.float16)
    for start in range(0, steps, batch):
        end = min(start + batch, steps)
        out[start:end] = embed_frames(encoder, {c: f[start:end] for c, f in frames.items()})
        if done is not None:
            done(end, steps)
    return out


def retrieval_embedding(features: np.ndarray) -> np.ndarray:
    """(N, tokens, dim) retrieval-camera features -> (N, tokens*dim) float32 for the index."""
    return np.ascontiguousarray(features.reshape(len(features), -1), dtype=np.float32)
