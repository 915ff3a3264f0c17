"""Observation adapters: canonical, openpi DROID and RICL client keys -> one Observation.

The key sets and every check live in client.contract (the robot-side client runs the
same checks before sending); this module wraps the result in the server's dataclass.
Validation errors say which key is wrong and what it should be.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from client import schema
from client.contract import (
    CANONICAL_STYLE,
    DROID_STYLE,
    RICL_STYLE,
    ObservationError,
    check_observation,
    detect_style,
)

__all__ = [
    "CANONICAL_STYLE",
    "DROID_STYLE",
    "RICL_STYLE",
    "Observation",
    "ObservationError",
    "detect_style",
    "parse_observation",
]


@dataclass(frozen=True)
class Observation:
    top_image: np.ndarray  # (H, W, 3) uint8
    side_image: np.ndarray
    wrist_image: np.ndarray
    state: np.ndarray  # (8,) float32
    prompt: str | None
    task: str | None
    style: str
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def images(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.top_image, self.side_image, self.wrist_image


def parse_observation(obs: Any, max_image_side: int = schema.MAX_IMAGE_SIDE) -> Observation:
    """Map any accepted key set onto an Observation, or raise ObservationError."""
    return Observation(**check_observation(obs, max_image_side))
