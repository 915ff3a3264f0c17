"""One demonstration episode as the store keeps it, and the action chunks retrieved from it.

What a valid demo is lives in ``client.contract`` (shared with the client and the server).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from client import schema
from client.chunking import GRIPPER_THRESHOLD
from client.contract import DemoError, DemoLimits
from client.contract import validate_demo as validate_contract

__all__ = ["Demo", "DemoError", "action_chunk", "unfinished_steps", "validate_demo"]


@dataclass(frozen=True)
class Demo:
    """Images (T,H,W,3) uint8 per camera, state (T,8) and actions (T,8) float32."""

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

    @classmethod
    def from_checked(cls, checked: dict[str, np.ndarray]) -> Demo:
        """From what ``client.contract.validate_demo`` returned."""
        return cls(*(checked[key] for key in schema.DEMO_KEYS))


def validate_demo(
    top_image: np.ndarray,
    side_image: np.ndarray,
    wrist_image: np.ndarray,
    state: np.ndarray,
    actions: np.ndarray,
    max_length: int = schema.MAX_DEMO_STEPS,
    max_image_side: int = schema.MAX_IMAGE_SIDE,
) -> Demo:
    """The contract's validator on loose arrays; a Demo or DemoError."""
    arrays = (top_image, side_image, wrist_image, state, actions)
    checked = validate_contract(
        dict(zip(schema.DEMO_KEYS, arrays, strict=True)), DemoLimits(max_length, max_image_side)
    )
    return Demo.from_checked(checked)


def action_chunk(actions: np.ndarray, step: int, horizon: int) -> np.ndarray:
    """The `horizon` actions from `step`, padded as RICL pads them.

    Past the end of the demo: zero joint velocities, the last gripper value held.
    """
    chunk = np.zeros((horizon, actions.shape[1]), dtype=np.float32)
    available = actions[step : step + horizon]
    chunk[: len(available)] = available
    chunk[len(available) :, schema.GRIPPER_INDEX] = actions[-1, schema.GRIPPER_INDEX]
    return chunk


def unfinished_steps(actions: np.ndarray) -> int:
    """How many leading steps of a demo come before it has finished: up to and including
    the step that first commands its last release (the gripper command, above
    GRIPPER_THRESHOLD for closed as in DROID, falling from closed to open); every step where
    the gripper is never released.

    The steps after the last release show the hand opening and rising away above the
    object it has just set down, which from one frame looks like the hand about to grasp
    it: retrieved for a robot that has not grasped yet, they replay a retreat.
    """
    closed = np.asarray(actions)[:, schema.GRIPPER_INDEX] > GRIPPER_THRESHOLD
    releases = np.flatnonzero(closed[:-1] & ~closed[1:]) + 1
    return int(releases[-1]) + 1 if len(releases) else len(closed)
