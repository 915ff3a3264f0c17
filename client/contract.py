"""The demo and observation contract, once: the validators client, store and server share.

numpy only (the client imports it without torch). The client runs ``validate_demo``
before an upload, the server on every upload body and the store builds its Demo from
its result, so the client refuses exactly what the server refuses, with the same
message. Every message says what is wrong and how to fix it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np

from client import schema


class DemoError(ValueError):
    """A demo that cannot be stored; the message says what is wrong and how to fix it."""


class ObservationError(ValueError):
    """An observation the server cannot use; the message names the key and the fix."""


@dataclass(frozen=True)
class DemoLimits:
    """The server's RICL_MAX_DEMO_STEPS and RICL_MAX_IMAGE_SIDE (their defaults here)."""

    max_steps: int = schema.MAX_DEMO_STEPS
    max_image_side: int = schema.MAX_IMAGE_SIDE


DEFAULT_LIMITS = DemoLimits()


def task_id_problem(task_id: object) -> str | None:
    """What is wrong with a task id, or None for a valid one."""
    if schema.is_task_id(task_id):
        return None
    shown = task_id[:80] if isinstance(task_id, str) else task_id
    return (
        f"invalid task id {shown!r}: use 1-64 characters of a-z, 0-9, '.', '_' or '-', "
        "starting with a letter or digit, nothing else (no slashes, spaces or trailing "
        "newline), e.g. 'stack-cubes'"
    )


# -- demos --------------------------------------------------------------------------------


def validate_demo(
    demo: object, limits: DemoLimits = DEFAULT_LIMITS, source: str | None = None
) -> dict[str, np.ndarray]:
    """Keys, shapes, dtypes, step count, image sides and value ranges of one demo.

    Returns only the demo keys: images uint8 (T,H,W,3) as sent (no copy), state and actions
    float32 (T,8). The step count is checked before anything is converted, so arrays
    that only declare a shape (header placeholders) are never materialised.
    Raises DemoError, its message prefixed with ``source`` when given.
    """
    try:
        return _validate_demo(demo, limits)
    except DemoError as exc:
        if source is None:
            raise
        raise DemoError(f"{source}: {exc}") from exc


def _validate_demo(demo: object, limits: DemoLimits) -> dict[str, np.ndarray]:
    if not isinstance(demo, Mapping):
        raise DemoError(f"a demo must be a map of key -> array, got {type(demo).__name__}")
    _check_keys(demo)
    for key in schema.DEMO_KEYS:
        if not isinstance(demo[key], np.ndarray):
            raise DemoError(
                f"{key} must be a numpy array, got {type(demo[key]).__name__}; "
                "wrap it in np.asarray(...)"
            )
    actions = demo[schema.ACTIONS]
    steps = actions.shape[0] if actions.ndim else 0
    if steps == 0:
        raise DemoError("the demo has no steps (T = 0); record at least one step")
    if steps > limits.max_steps:
        raise DemoError(
            f"the demo has {steps} steps; the limit is {limits.max_steps} "
            "(RICL_MAX_DEMO_STEPS): split it or drop frames"
        )
    checked = {
        schema.ACTIONS: _demo_vectors(schema.ACTIONS, actions, steps, schema.ACTION_DIM),
        schema.STATE: _demo_vectors(schema.STATE, demo[schema.STATE], steps, schema.STATE_DIM),
    }
    for key in schema.IMAGE_KEYS:
        checked[key] = _demo_images(key, demo[key], steps, limits.max_image_side)
    return {key: checked[key] for key in schema.DEMO_KEYS}


def _check_keys(demo: Mapping[Any, Any]) -> None:
    missing = [key for key in schema.DEMO_KEYS if key not in demo]
    if not missing:
        return
    hint = ""
    if all(key in demo for key in schema.RICL_DEMO_KEYS):
        hint = " This looks like RICL's processed_demo.npz: use --ricl-layout / load_ricl_demo."
    raise DemoError(
        f"missing keys {missing}; a demo needs {list(schema.DEMO_KEYS)}, "
        f"it has {sorted(map(str, demo))[:12]}.{hint}"
    )


def _demo_vectors(key: str, values: np.ndarray, steps: int, dim: int) -> np.ndarray:
    if values.dtype.kind not in "fiu":
        raise DemoError(f"{key} must be numeric, got dtype {values.dtype}")
    if values.ndim != 2 or values.shape[1] != dim:
        raise DemoError(f"{key} must have shape (T, {dim}), got {values.shape}")
    if values.shape[0] != steps:
        raise DemoError(
            f"{key} has {values.shape[0]} steps but {schema.ACTIONS} has {steps}; "
            "every key needs the same number of steps T"
        )
    return _in_range(key, values.astype(np.float32), DemoError)


def _demo_images(key: str, images: np.ndarray, steps: int, max_side: int) -> np.ndarray:
    if images.ndim != 4 or images.shape[-1] != 3:
        raise DemoError(
            f"{key} must have shape (T, H, W, 3) (RGB, channels last), got {images.shape}"
        )
    _check_uint8(key, images, DemoError)
    if images.shape[0] != steps:
        raise DemoError(
            f"{key} has {images.shape[0]} steps but {schema.ACTIONS} has {steps}; "
            "every key needs the same number of steps T"
        )
    _check_sides(key, images.shape[1:3], max_side, DemoError)
    return images


# -- observations ---------------------------------------------------------------------------


def check_image(key: str, value: Any, max_side: int = schema.MAX_IMAGE_SIDE) -> np.ndarray:
    """One observation image: (H, W, 3) uint8, sides within the limits."""
    if not isinstance(value, np.ndarray):
        raise ObservationError(f"{key} must be an HxWx3 uint8 array, got {type(value).__name__}")
    if value.ndim != 3 or value.shape[2] != 3:
        raise ObservationError(
            f"{key} must have shape (H, W, 3) (RGB, channels last), got {value.shape}"
        )
    _check_uint8(key, value, ObservationError)
    _check_sides(key, value.shape[:2], max_side, ObservationError)
    return value


def check_vector(key: str, value: Any, size: int) -> np.ndarray:
    """One observation vector (state, joints, gripper): finite, in range, float32 (size,)."""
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
    return _in_range(key, array.astype(np.float32), ObservationError)


def check_prompt(key: str, value: Any) -> str | None:
    """An optional prompt: a string of at most MAX_PROMPT_CHARS (as for task prompts)."""
    prompt = _optional_str(key, value)
    if prompt is not None and len(prompt) > schema.MAX_PROMPT_CHARS:
        raise ObservationError(
            f"{key} is {len(prompt)} characters; the limit is {schema.MAX_PROMPT_CHARS} "
            "(as for task prompts): send the task's prompt, or select the task with ?task=<id>"
        )
    return prompt


def check_task_key(value: Any) -> str | None:
    """An observation's optional ``task``: a task id."""
    task = _optional_str(schema.TASK, value)
    problem = None if task is None else task_id_problem(task)
    if problem is not None:
        raise ObservationError(f"{schema.TASK}: {problem}")
    return task


# The key sets the server accepts: canonical, openpi DROID and RICL's query_* keys.
CANONICAL_STYLE, DROID_STYLE, RICL_STYLE = "canonical", "droid", "ricl"
OBSERVATION_IMAGE_KEYS = {
    CANONICAL_STYLE: schema.IMAGE_KEYS,
    DROID_STYLE: (
        "observation/exterior_image_1_left",
        "observation/exterior_image_2_left",
        "observation/wrist_image_left",
    ),
    RICL_STYLE: ("query_top_image", "query_right_image", "query_wrist_image"),
}
OBSERVATION_PROMPT_KEYS = {
    CANONICAL_STYLE: schema.PROMPT,
    DROID_STYLE: schema.PROMPT,
    RICL_STYLE: "query_prompt",
}
# The key whose presence says which set an observation uses, in the order they are tried.
OBSERVATION_MARKERS = {
    RICL_STYLE: "query_state",
    DROID_STYLE: "observation/joint_position",
    CANONICAL_STYLE: schema.STATE,
}


class ObservationParts(TypedDict):
    """A checked observation on the canonical names (the server's Observation fields)."""

    top_image: np.ndarray
    side_image: np.ndarray
    wrist_image: np.ndarray
    state: np.ndarray
    prompt: str | None
    task: str | None
    style: str
    warnings: tuple[str, ...]


def check_observation(obs: Any, max_image_side: int = schema.MAX_IMAGE_SIDE) -> ObservationParts:
    """Every check the server makes of one observation, in its order, with its messages.

    The robot-side client runs it before sending, so a bad observation fails without a
    round trip. Raises ObservationError.
    """
    if not isinstance(obs, dict):
        raise ObservationError(f"an observation must be a msgpack map, got {type(obs).__name__}")
    style = detect_style(obs)
    warnings: list[str] = []
    images = [
        _observation_image(obs, style, camera, key, max_image_side, warnings)
        for camera, key in zip(schema.CAMERAS, OBSERVATION_IMAGE_KEYS[style], strict=True)
    ]
    top, side, wrist = images
    prompt_key = OBSERVATION_PROMPT_KEYS[style]
    return ObservationParts(
        top_image=top,
        side_image=top if side is None else side,
        wrist_image=wrist,
        state=_observation_state(obs, style),
        prompt=check_prompt(prompt_key, obs.get(prompt_key)),
        task=check_task_key(obs.get(schema.TASK)),
        style=style,
        warnings=tuple(warnings),
    )


def detect_style(obs: dict[str, Any]) -> str:
    """Which key set an observation uses (by its state key)."""
    for style, marker in OBSERVATION_MARKERS.items():
        if marker in obs:
            return style
    raise ObservationError(
        "cannot tell which keys this observation uses: send 'observation/state' (8,) with "
        "'observation/top_image', 'observation/side_image', 'observation/wrist_image'; or the "
        "openpi DROID keys ('observation/joint_position', 'observation/gripper_position', "
        "'observation/exterior_image_1_left', ...); or RICL's 'query_*' keys. "
        f"Got keys: {sorted(map(str, obs))[:12]}"
    )


def _observation_image(
    obs: dict[str, Any],
    style: str,
    camera: str,
    key: str,
    max_side: int,
    warnings: list[str],
) -> np.ndarray | None:
    if key in obs:
        return check_image(key, obs[key], max_side)
    if style == DROID_STYLE and camera == "side":
        # openpi's DROID client sends only one exterior camera: say so in the reply.
        warnings.append(f"no '{key}': side camera filled with the top camera's image")
        return None
    raise ObservationError(f"missing key '{key}' ({camera} camera, HxWx3 uint8)")


def _observation_state(obs: dict[str, Any], style: str) -> np.ndarray:
    if style != DROID_STYLE:
        key = OBSERVATION_MARKERS[style]
        return check_vector(key, obs[key], schema.STATE_DIM)
    joints = check_vector("observation/joint_position", obs["observation/joint_position"], 7)
    if "observation/gripper_position" not in obs:
        raise ObservationError("missing key 'observation/gripper_position' (shape (1,))")
    gripper = check_vector("observation/gripper_position", obs["observation/gripper_position"], 1)
    return np.concatenate([joints, gripper])


def _optional_str(key: str, value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.dtype.kind == "U" and value.size == 1:
        value = str(value.item())
    if not isinstance(value, str):
        raise ObservationError(f"{key} must be a string, got {type(value).__name__}")
    return value


# -- shared checks ----------------------------------------------------------------------------


def _check_uint8(key: str, images: np.ndarray, error: type[ValueError]) -> None:
    if images.dtype != np.uint8:
        raise error(
            f"{key} must be uint8 (0-255), got {images.dtype}; for floats in [0, 1] use "
            "(images * 255).round().astype(np.uint8)"
        )


def _check_sides(key: str, sides: tuple[int, ...], max_side: int, error: type[ValueError]) -> None:
    if min(sides) < schema.MIN_IMAGE_SIDE or max(sides) > max_side:
        raise error(
            f"{key} frames are {sides[0]}x{sides[1]}; sides must be between "
            f"{schema.MIN_IMAGE_SIDE} and {max_side} pixels"
        )


def _in_range(key: str, values: np.ndarray, error: type[ValueError]) -> np.ndarray:
    if not np.isfinite(values).all():
        raise error(f"{key} contains NaN or infinity")
    if np.abs(values).max(initial=0) > schema.MAX_ABS_VALUE:
        raise error(f"{key} has values beyond +-{schema.MAX_ABS_VALUE:g}; is it in radians?")
    return values
