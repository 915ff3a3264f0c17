"""Observation adapters: canonical, openpi DROID and RICL client keys -> one Observation.

Each accepted key set is a small table from our canonical names to the sender's; each
value is checked by client.contract (the checks the client shares). Validation errors
say which key is wrong and what it should be.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from client import schema
from client.contract import (
    ObservationError,
    check_image,
    check_prompt,
    check_task_key,
    check_vector,
)

__all__ = ["Observation", "ObservationError", "detect_style", "parse_observation"]

DROID_STYLE, RICL_STYLE, CANONICAL_STYLE = "droid", "ricl", "canonical"

_IMAGE_KEYS = {
    CANONICAL_STYLE: (schema.TOP_IMAGE, schema.SIDE_IMAGE, schema.WRIST_IMAGE),
    DROID_STYLE: (
        "observation/exterior_image_1_left",
        "observation/exterior_image_2_left",
        "observation/wrist_image_left",
    ),
    RICL_STYLE: ("query_top_image", "query_right_image", "query_wrist_image"),
}
_PROMPT_KEYS = {CANONICAL_STYLE: "prompt", DROID_STYLE: "prompt", RICL_STYLE: "query_prompt"}
_MARKERS = {
    RICL_STYLE: "query_state",
    DROID_STYLE: "observation/joint_position",
    CANONICAL_STYLE: schema.STATE,
}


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


def detect_style(obs: dict[str, Any]) -> str:
    for style, marker in _MARKERS.items():
        if marker in obs:
            return style
    raise ObservationError(
        "cannot tell which keys this observation uses: send 'observation/state' (8,) with "
        "'observation/top_image', 'observation/side_image', 'observation/wrist_image'; or the "
        "openpi DROID keys ('observation/joint_position', 'observation/gripper_position', "
        "'observation/exterior_image_1_left', ...); or RICL's 'query_*' keys. "
        f"Got keys: {sorted(map(str, obs))[:12]}"
    )


def _state(obs: dict[str, Any], style: str) -> np.ndarray:
    if style == DROID_STYLE:
        joints = check_vector("observation/joint_position", obs["observation/joint_position"], 7)
        if "observation/gripper_position" not in obs:
            raise ObservationError("missing key 'observation/gripper_position' (shape (1,))")
        gripper = check_vector(
            "observation/gripper_position", obs["observation/gripper_position"], 1
        )
        return np.concatenate([joints, gripper])
    key = _MARKERS[style]
    return check_vector(key, obs[key], schema.STATE_DIM)


def parse_observation(obs: Any, max_image_side: int = schema.MAX_IMAGE_SIDE) -> Observation:
    """Map any accepted key set onto an Observation, or raise ObservationError."""
    if not isinstance(obs, dict):
        raise ObservationError(f"an observation must be a msgpack map, got {type(obs).__name__}")
    style = detect_style(obs)
    warnings: list[str] = []
    images = []
    for camera, key in zip(schema.CAMERAS, _IMAGE_KEYS[style], strict=True):
        if key not in obs:
            if style == DROID_STYLE and camera == "side":
                # openpi's DROID client sends only one exterior camera: say so in the reply.
                warnings.append(f"no '{key}': side camera filled with the top camera's image")
                images.append(None)
                continue
            raise ObservationError(f"missing key '{key}' ({camera} camera, HxWx3 uint8)")
        images.append(check_image(key, obs[key], max_image_side))
    if images[1] is None:
        images[1] = images[0]
    return Observation(
        top_image=images[0],
        side_image=images[1],
        wrist_image=images[2],
        state=_state(obs, style),
        prompt=check_prompt(_PROMPT_KEYS[style], obs.get(_PROMPT_KEYS[style])),
        task=check_task_key(obs.get(schema.TASK)),
        style=style,
        warnings=tuple(warnings),
    )
