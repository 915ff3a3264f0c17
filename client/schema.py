"""Names, sizes and limits of the wire contract: observation and demo keys, dimensions.

The one place these are defined; ``client.contract`` holds the validators that apply
them, and the server and the retrieval store import both rather than restating them.
The server maps every accepted key set onto the canonical keys below.
"""

from __future__ import annotations

import re

CAMERAS = ("top", "side", "wrist")
TOP_IMAGE = "observation/top_image"
SIDE_IMAGE = "observation/side_image"
WRIST_IMAGE = "observation/wrist_image"
IMAGE_KEYS = (TOP_IMAGE, SIDE_IMAGE, WRIST_IMAGE)
STATE = "observation/state"
ACTIONS = "actions"
PROMPT = "prompt"
TASK = "task"

STATE_DIM = 8  # 7 joint positions + gripper position
ACTION_DIM = 8  # 7 joint velocities + gripper position
HORIZON = 15  # actions per chunk
CONTROL_HZ = 15
GRIPPER_INDEX = 7

# Keys of one uploaded demo (npz or msgpack): images (T,H,W,3) uint8, state and actions (T,8).
DEMO_KEYS = (*IMAGE_KEYS, STATE, ACTIONS)

# RICL's processed_demo.npz keys -> ours (a demo sent in RICL's layout gets a hint).
RICL_DEMO_KEYS = {
    "top_image": TOP_IMAGE,
    "right_image": SIDE_IMAGE,
    "wrist_image": WRIST_IMAGE,
    "state": STATE,
    "actions": ACTIONS,
}

# Anchored for callers that use re.match; check ids with is_task_id (fullmatch: a trailing
# newline passes re.match with '$').
TASK_ID_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
TASK_ID_RE = re.compile(TASK_ID_PATTERN.strip("^$"))
# Demo ids are assigned by the server: demo-000001, demo-000002, ... (never reused).
DEMO_ID_RE = re.compile(r"demo-(\d{6,12})")

# Limits every validator applies (the server's settings default to them).
MAX_PROMPT_CHARS = 1000  # task prompts (PUT /v1/tasks) and observation prompts alike
MAX_ABS_VALUE = 1e3  # no joint position or velocity is anywhere near this
MIN_IMAGE_SIDE = 8
MAX_IMAGE_SIDE = 2048  # RICL_MAX_IMAGE_SIDE
MAX_DEMO_STEPS = 3000  # RICL_MAX_DEMO_STEPS


def is_task_id(value: object) -> bool:
    return isinstance(value, str) and TASK_ID_RE.fullmatch(value) is not None


def is_demo_id(value: object) -> bool:
    return isinstance(value, str) and DEMO_ID_RE.fullmatch(value) is not None


def numbered_demo_id(number: int) -> str:
    """The id the server gives a task's NUMBER-th demo (1 first): demo-000001."""
    return f"demo-{number:06d}"
