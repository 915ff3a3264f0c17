"""The Franka environment: DROID observations and actions at 15 Hz.

Observation (canonical keys of client/schema.py): three 224x224x3 uint8 images
(top/exterior, side, wrist), `observation/state` = 7 joint positions + normalised
finger closure in [0, 1] (float32), and the task's prompt.
Action: 7 joint velocities (rad/s) + gripper position (0 = open, 1 = closed), each
within [-1, 1] (RICL clips every dimension to [-1, 1] at deploy; 1 rad/s is below
every Panda joint's velocity limit). The action at step t is executed for one
control period (33 physics steps) after observing step t.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import mujoco
import numpy as np

from client import schema
from sim_client import scene as scene_lib
from sim_client.objects import ObjectSpec

log = logging.getLogger(__name__)

IMAGE_SIZE = 224
CAMERA_KEYS = {"top": schema.TOP_IMAGE, "side": schema.SIDE_IMAGE, "wrist": schema.WRIST_IMAGE}
ACTION_LOW = -1.0
ACTION_HIGH = 1.0
SETTLE_STEPS = 120  # physics steps after placing objects, before the first observation
HOME_NOISE = 0.03  # rad, uniform noise on the home posture at reset (the default spread)


class ActionError(ValueError):
    """An action the robot must not execute (wrong shape, NaN or infinite values)."""


def check_action(action: object) -> np.ndarray:
    """Validate one action; return it as (8,) float64 clipped to [-1, 1].

    Raises ActionError for a wrong shape or non-finite values. Values out of range
    are clipped (and logged), as RICL's deploy loop does.
    """
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"action must be numeric, got {type(action).__name__}") from exc
    if arr.shape != (schema.ACTION_DIM,):
        raise ActionError(
            f"action must have shape ({schema.ACTION_DIM},): 7 joint velocities + gripper, "
            f"got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        bad = [int(i) for i in np.flatnonzero(~np.isfinite(arr))]
        raise ActionError(f"action has non-finite values (NaN/inf) at dims {bad}: {arr}")
    clipped = np.clip(arr, ACTION_LOW, ACTION_HIGH)
    if not np.array_equal(clipped, arr):
        dims = [int(i) for i in np.flatnonzero(clipped != arr)]
        log.debug("clipped action dims %s to [-1, 1]: %s", dims, arr)
    clipped[schema.GRIPPER_INDEX] = np.clip(clipped[schema.GRIPPER_INDEX], 0.0, 1.0)
    return clipped


@dataclass
class Layout:
    """Initial poses: object key -> (x, y, yaw); receptacle key -> (x, y, yaw)."""

    objects: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    receptacles: dict[str, tuple[float, float, float]] = field(default_factory=dict)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class FrankaEnv:
    """A Panda on a table with the objects and receptacles of one scene."""

    def __init__(
        self,
        scene: scene_lib.SceneSpec,
        prompt: str = "",
        render: bool = True,
        home_noise: float = HOME_NOISE,
    ):
        if home_noise < 0:
            raise ValueError(f"home_noise must be >= 0 rad, got {home_noise}")
        self.scene = scene
        self.home_noise = home_noise
        self.prompt = prompt
        self.model = scene_lib.build_model(scene)
        self.data = mujoco.MjData(self.model)
        self.render_enabled = render
        self._renderer: mujoco.Renderer | None = None
        self.steps = 0
        self.clipped_actions = 0
        self._arm_qpos = np.array([self.model.joint(j).qposadr[0] for j in scene_lib.ARM_JOINTS])
        self._arm_dof = np.array([self.model.joint(j).dofadr[0] for j in scene_lib.ARM_JOINTS])
        self._finger_qpos = np.array(
            [self.model.joint(j).qposadr[0] for j in scene_lib.FINGER_JOINTS]
        )
        self.tcp_site = self.model.site("hand/TCP").id
        self.hand_body = self.model.body("hand/panda_hand").id

    # --- state -------------------------------------------------------------------------
    @property
    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self._arm_qpos].copy()

    @property
    def gripper_closure(self) -> float:
        """Normalised finger closure: 0 open, 1 closed."""
        opening = float(self.data.qpos[self._finger_qpos].sum())
        return float(np.clip(1.0 - opening / (2 * scene_lib.FINGER_TRAVEL), 0.0, 1.0))

    def state(self) -> np.ndarray:
        return np.append(self.arm_qpos, self.gripper_closure).astype(np.float32)

    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    def tcp_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_rot(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def body_yaw(self, name: str) -> float:
        rot = self.body_rot(name)
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def finger_contacts(self, body_name: str) -> int:
        """How many fingers (0, 1, 2) touch the body (or its sub-bodies)."""
        body_id = self.model.body(body_name).id
        fingers = [self.model.geom(g).id for g in scene_lib.FINGER_GEOMS]
        touching = set()
        for c in self.data.contact[: self.data.ncon]:
            for finger, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if (
                    finger in fingers
                    and self.model.body_rootid[self.model.geom_bodyid[other]] == body_id
                ):
                    touching.add(finger)
        return len(touching)

    def in_contact(self, body_a: str, body_b: str) -> bool:
        a, b = self.model.body(body_a).id, self.model.body(body_b).id
        for c in self.data.contact[: self.data.ncon]:
            ba = self.model.body_rootid[self.model.geom_bodyid[c.geom1]]
            bb = self.model.body_rootid[self.model.geom_bodyid[c.geom2]]
            if {ba, bb} == {a, b}:
                return True
        return False

    # --- reset and step ------------------------------------------------------------------
    def reset(self, layout: Layout, rng: np.random.Generator) -> dict:
        """Place the robot at home (uniform noise of `home_noise` rad per joint) and the
        objects as in `layout`."""
        mujoco.mj_resetData(self.model, self.data)
        qpos = scene_lib.HOME_QPOS + rng.uniform(-self.home_noise, self.home_noise, 7)
        self.data.qpos[self._arm_qpos] = qpos
        self.data.act[:7] = qpos  # the integrated position targets, or the arm jumps
        self.data.qpos[self._finger_qpos] = scene_lib.FINGER_TRAVEL
        self.data.ctrl[:] = 0.0
        self.data.ctrl[7] = 1.0  # open
        for obj in self.scene.objects:
            x, y, yaw = layout.objects[obj.key]
            self._place_free_body(obj, x, y, yaw)
        for rcp in self.scene.receptacles:
            x, y, yaw = layout.receptacles[rcp.key]
            mocap = self.model.body(rcp.body).mocapid[0]
            self.data.mocap_pos[mocap] = [x, y, 0.0]
            self.data.mocap_quat[mocap] = _yaw_quat(yaw)
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=SETTLE_STEPS)
        self.steps = 0
        self.clipped_actions = 0
        return self.observation()

    def _place_free_body(self, obj: ObjectSpec, x: float, y: float, yaw: float) -> None:
        joint = self.model.joint(f"{obj.body}/free")
        adr = joint.qposadr[0]
        self.data.qpos[adr : adr + 3] = [x, y, obj.half_height + 0.001]
        self.data.qpos[adr + 3 : adr + 7] = _yaw_quat(yaw)

    def step(self, action: object) -> dict:
        """Execute one action for one control period; return the next observation."""
        act = check_action(action)
        if not np.array_equal(act, np.asarray(action, np.float64)):
            self.clipped_actions += 1
        self.data.ctrl[:7] = act[:7]
        self.data.ctrl[7] = 1.0 - act[schema.GRIPPER_INDEX]  # hand actuator: 1 = open
        mujoco.mj_step(self.model, self.data, nstep=scene_lib.SUBSTEPS)
        self.steps += 1
        return self.observation()

    # --- rendering -----------------------------------------------------------------------
    def render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def observation(self) -> dict:
        obs: dict = {schema.STATE: self.state(), schema.PROMPT: self.prompt}
        for camera, key in CAMERA_KEYS.items():
            if self.render_enabled:
                obs[key] = self.render(camera)
            else:
                obs[key] = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
        return obs

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


__all__ = ["ActionError", "FrankaEnv", "Layout", "check_action"]
