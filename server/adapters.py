"""Observation adapters: canonical, openpi DROID and RICL client keys -> one Observation.

Each accepted key set is a small table from our canonical names to the sender's.
Validation errors say which key is wrong and what it should be.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from client import schema
from retrieval_store.demo import MAX_ABS_VALUE

MAX_PROMPT_CHARS = 1000  # task prompts (PUT /v1/tasks) and observation prompts alike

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


class ObservationError(ValueError):
    """An observation the server cannot use; the message names the key and the fix."""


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


def check_image(key: str, value: Any, max_side: int) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ObservationError(f"{key} must be an HxWx3 uint8 array, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise ObservationError(
            f"{key} must be uint8 (0-255), got {value.dtype}; convert with "
            "(image * 255).astype(np.uint8) if it is float in [0, 1]"
        )
    if value.ndim != 3 or value.shape[2] != 3:
        raise ObservationError(
            f"{key} must have shape (H, W, 3) (RGB, channels last), got {value.shape}"
        )
    if min(value.shape[:2]) < 8 or max(value.shape[:2]) > max_side:
        raise ObservationError(
            f"{key} is {value.shape[0]}x{value.shape[1]}; sides must be "
            f"between 8 and {max_side} pixels"
        )
    return value


def check_vector(key: str, value: Any, size: int) -> np.ndarray:
    array = None
    if isinstance(value, list | tuple | np.ndarray):
        try:
            array = np.asarray(value)
        except (ValueError, TypeError, OverflowError):  # ragged or nested lists
            array = None
    if array is None or array.dtype.kind not in "fiub":
        raise ObservationError(f"{key} must be a numeric array of shape ({size},)")
    if array.shape != (size,):
        raise ObservationError(f"{key} must have shape ({size},), got {array.shape}")
    array = array.astype(np.float32)
    if not np.isfinite(array).all():
        raise ObservationError(f"{key} contains NaN or infinity")
    if np.abs(array).max(initial=0) > MAX_ABS_VALUE:  # the same bound as demo state
        raise ObservationError(f"{key} has values beyond +-{MAX_ABS_VALUE:g}; is it in radians?")
    return array


def _optional_str(obs: dict[str, Any], key: str) -> str | None:
    value = obs.get(key)
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.dtype.kind == "U" and value.size == 1:
        value = str(value.item())
    if not isinstance(value, str):
        raise ObservationError(f"{key} must be a string, got {type(value).__name__}")
    return value


def _prompt(obs: dict[str, Any], key: str) -> str | None:
    prompt = _optional_str(obs, key)
    if prompt is not None and len(prompt) > MAX_PROMPT_CHARS:
        raise ObservationError(
            f"{key} is {len(prompt)} characters; the limit is {MAX_PROMPT_CHARS} "
            "(as for task prompts): send the task's prompt, or select the task with ?task=<id>"
        )
    return prompt


def _task(obs: dict[str, Any]) -> str | None:
    task = _optional_str(obs, schema.TASK)
    if task is not None and re.fullmatch(schema.TASK_ID_PATTERN, task) is None:
        raise ObservationError(
            f"{schema.TASK} {task[:80]!r} is not a task id: 1-64 characters of a-z, 0-9, "
            "'.', '_' or '-', starting with a letter or digit"
        )
    return task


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


def parse_observation(obs: Any, max_image_side: int = 2048) -> Observation:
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
        prompt=_prompt(obs, _PROMPT_KEYS[style]),
        task=_task(obs),
        style=style,
        warnings=tuple(warnings),
    )
