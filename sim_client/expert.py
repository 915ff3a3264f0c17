"""Scripted experts: a Cartesian controller and a waypoint state machine over it.

Each tick the controller turns a TCP target (position + yaw, hand pointing down)
into joint velocities by damped least squares on the TCP site Jacobian, with a
null-space pull toward the home posture, and scales them so every joint stays
within EXPERT_MAX_JOINT_VEL rad/s (inside the [-1, 1] action box). A plan is a list
of phase factories; a phase is built when it starts, so its target can use where
things are at that moment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from sim_client.env import FrankaEnv
from sim_client.scene import HOME_QPOS

EXPERT_MAX_JOINT_VEL = 0.9  # rad/s
POS_GAIN = 7.5  # 1/s
ROT_GAIN = 5.0  # 1/s
MAX_LIN_SPEED = 0.25  # m/s
MAX_ROT_SPEED = 1.5  # rad/s
DLS_LAMBDA = 0.05
NULL_GAIN = 0.5


def down_rotation(yaw: float) -> np.ndarray:
    """Rotation of a hand pointing down (z = -world z) with its x axis at `yaw`."""
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def hand_yaw(env: FrankaEnv) -> float:
    rot = env.tcp_rot()
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def closest_yaw(yaw: float, symmetry: float, current: float) -> float:
    """The yaw equivalent to `yaw` under `symmetry` (0 = any) that is closest to `current`."""
    if symmetry <= 0:
        return current
    k = np.round((current - yaw) / symmetry)
    return float(yaw + k * symmetry)


def orientation_error(rot: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector that turns `rot` toward `target` (world frame)."""
    return 0.5 * sum(np.cross(rot[:, i], target[:, i]) for i in range(3))


class CartesianController:
    """Joint velocities that move the TCP toward a target pose."""

    def __init__(self, env: FrankaEnv):
        self.env = env
        self._jacp = np.zeros((3, env.model.nv))
        self._jacr = np.zeros((3, env.model.nv))

    def joint_velocities(
        self, target_pos: np.ndarray, target_yaw: float, max_speed: float = MAX_LIN_SPEED
    ) -> np.ndarray:
        env = self.env
        mujoco.mj_jacSite(env.model, env.data, self._jacp, self._jacr, env.tcp_site)
        dofs = env._arm_dof
        jac = np.vstack([self._jacp[:, dofs], self._jacr[:, dofs]])
        lin = POS_GAIN * (np.asarray(target_pos) - env.tcp_pos())
        lin *= min(1.0, max_speed / max(np.linalg.norm(lin), 1e-9))
        rot = ROT_GAIN * orientation_error(env.tcp_rot(), down_rotation(target_yaw))
        rot *= min(1.0, MAX_ROT_SPEED / max(np.linalg.norm(rot), 1e-9))
        twist = np.concatenate([lin, rot])
        jjt = jac @ jac.T + DLS_LAMBDA**2 * np.eye(6)
        pinv = jac.T @ np.linalg.inv(jjt)
        qd = pinv @ twist
        null = np.eye(7) - pinv @ jac
        qd += null @ (NULL_GAIN * (HOME_QPOS - env.arm_qpos))
        peak = np.max(np.abs(qd))
        if peak > EXPERT_MAX_JOINT_VEL:
            qd *= EXPERT_MAX_JOINT_VEL / peak
        return qd


@dataclass
class Phase:
    """Move the TCP to `pos` at `yaw` with the gripper at `gripper`.

    Done once within `tol` metres (and `min_ticks` have passed, e.g. for the
    gripper to close); gives up after `max_ticks`.
    """

    name: str
    pos: np.ndarray
    yaw: float
    gripper: float
    tol: float = 0.01
    min_ticks: int = 0
    max_ticks: int = 60
    max_speed: float = MAX_LIN_SPEED


PhaseFactory = Callable[[FrankaEnv], Phase]


class ScriptedExpert:
    """Runs a plan of phases; `act` gives one action per control step."""

    def __init__(self, env: FrankaEnv, plan: list[PhaseFactory]):
        self.env = env
        self.controller = CartesianController(env)
        self.plan = list(plan)
        self.index = 0
        self.phase: Phase | None = None
        self.ticks = 0
        self.timeouts: list[str] = []
        self._last_gripper = 0.0

    @property
    def done(self) -> bool:
        return self.index >= len(self.plan)

    @property
    def phase_name(self) -> str:
        return self.phase.name if self.phase is not None and not self.done else "done"

    def _advance_if_finished(self) -> None:
        phase = self.phase
        if phase is None:
            return
        close = np.linalg.norm(phase.pos - self.env.tcp_pos()) < phase.tol
        if (close and self.ticks >= phase.min_ticks) or self.ticks >= phase.max_ticks:
            if not close:
                self.timeouts.append(phase.name)
            self.index += 1
            self.phase = None

    def act(self) -> np.ndarray:
        self._advance_if_finished()
        if self.done:
            return np.append(np.zeros(7), self._last_gripper)
        if self.phase is None:
            self.phase = self.plan[self.index](self.env)
            self.ticks = 0
        phase = self.phase
        qd = self.controller.joint_velocities(phase.pos, phase.yaw, phase.max_speed)
        self.ticks += 1
        self._last_gripper = phase.gripper
        return np.append(qd, phase.gripper)
