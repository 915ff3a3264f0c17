"""One demonstration episode: validation and the action chunks retrieved from it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERAS = ("top", "side", "wrist")
STATE_DIM = 8
ACTION_DIM = 8
GRIPPER_INDEX = 7
MAX_ABS_VALUE = 1e3  # no joint position or velocity is anywhere near this


class DemoError(ValueError):
    """A demo that cannot be stored; the message says what is wrong and how to fix it."""


@dataclass(frozen=True)
class Demo:
    """Images (T,S,S,3) uint8 per camera, state (T,8) and actions (T,8) float32."""

    top_image: np.ndarray
    side_image: np.ndarray
    wrist_image: np.ndarray
    state: np.ndarray
    actions: np.ndarray

    @property
    def length(self) -> int:
        return len(self.actions)

    def images(self, camera: str) -> np.ndarray:
        return getattr(self, f"{camera}_image")


def _check_images(name: str, images: np.ndarray, length: int, max_side: int) -> None:
    if images.dtype != np.uint8:
        raise DemoError(
            f"{name} must be uint8 (0-255), got {images.dtype}; convert with "
            f".astype(np.uint8) after scaling"
        )
    if images.ndim != 4 or images.shape[-1] != 3:
        raise DemoError(f"{name} must have shape (T, H, W, 3), got {images.shape}")
    if images.shape[0] != length:
        raise DemoError(
            f"{name} has {images.shape[0]} steps but actions has {length}; "
            "every key needs the same number of steps T"
        )
    if min(images.shape[1:3]) < 8 or max(images.shape[1:3]) > max_side:
        raise DemoError(
            f"{name} frames are {images.shape[1]}x{images.shape[2]}; sides must be between 8 "
            f"and {max_side} pixels"
        )


def _check_vectors(name: str, values: np.ndarray, length: int, dim: int) -> np.ndarray:
    if values.dtype.kind not in "fiu":
        raise DemoError(f"{name} must be numeric, got dtype {values.dtype}")
    if values.ndim != 2 or values.shape[1] != dim:
        raise DemoError(f"{name} must have shape (T, {dim}), got {values.shape}")
    if values.shape[0] != length:
        raise DemoError(f"{name} has {values.shape[0]} steps but actions has {length}")
    values = values.astype(np.float32)
    if not np.isfinite(values).all():
        raise DemoError(f"{name} contains NaN or infinity")
    if np.abs(values).max(initial=0) > MAX_ABS_VALUE:
        raise DemoError(f"{name} has values beyond +-{MAX_ABS_VALUE:g}; is it in radians?")
    return values


def _as_array(name: str, value: object) -> np.ndarray:
    try:
        return np.asarray(value)
    except (ValueError, TypeError, OverflowError) as exc:  # ragged or nested lists
        raise DemoError(f"{name} must be an array, not a ragged or nested list") from exc


def validate_demo(
    top_image: np.ndarray,
    side_image: np.ndarray,
    wrist_image: np.ndarray,
    state: np.ndarray,
    actions: np.ndarray,
    max_length: int = 10_000,
    max_image_side: int = 2048,
) -> Demo:
    """Check shapes, dtypes and values; return a Demo or raise DemoError."""
    actions = _as_array("actions", actions)
    if actions.ndim < 1 or actions.shape[0] == 0:
        raise DemoError("the demo has no steps (T = 0); record at least one step")
    length = actions.shape[0]
    if length > max_length:
        raise DemoError(f"the demo has {length} steps; the limit is {max_length}")
    actions = _check_vectors("actions", actions, length, ACTION_DIM)
    state = _check_vectors(
        "observation/state", _as_array("observation/state", state), length, STATE_DIM
    )
    images = {"top": top_image, "side": side_image, "wrist": wrist_image}
    for camera, frames in images.items():
        images[camera] = _as_array(f"observation/{camera}_image", frames)
        _check_images(f"observation/{camera}_image", images[camera], length, max_image_side)
    return Demo(images["top"], images["side"], images["wrist"], state, actions)


def action_chunk(actions: np.ndarray, step: int, horizon: int) -> np.ndarray:
    """The `horizon` actions from `step`, padded as RICL pads them.

    Past the end of the demo: zero joint velocities, the last gripper value held.
    """
    chunk = np.zeros((horizon, actions.shape[1]), dtype=np.float32)
    available = actions[step : step + horizon]
    chunk[: len(available)] = available
    chunk[len(available) :, GRIPPER_INDEX] = actions[-1, GRIPPER_INDEX]
    return chunk
