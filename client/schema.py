"""Names and sizes shared by every robot-side tool: observation keys, dimensions.

The server maps every accepted key set onto the canonical keys below.
"""

from __future__ import annotations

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

TASK_ID_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
