"""Objects and receptacles on the table: their shapes, colours, and how to grasp them.

An object is a free body (`obj/<key>`); a receptacle is a mocap body (`rcp/<key>`)
placed at reset. Each object knows what the expert needs: the height of its grasp
point, how far its gripper yaw may be turned by symmetry, and its footprint for
placing things apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

Rgba = tuple[float, float, float, float]

TABLE_Z = 0.0  # height of the table top; the robot base stands on it at the origin


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable (or pushable) free object.

    shape: box (half sizes x,y,z), cylinder (radius, half height), sphere (radius),
    ellipsoid (half axes x,y,z), dish (radius, rim height: a flat disc with a raised
    rim, grasped at the rim), squeegee (blade half length, handle half height: a
    blade on the table with an upright handle, grasped at the handle).
    """

    key: str
    noun: str
    shape: str
    size: tuple[float, ...]
    rgba: Rgba
    mass: float = 0.05
    friction: float = 1.5

    @property
    def body(self) -> str:
        return f"obj/{self.key}"

    @property
    def half_height(self) -> float:
        """Height of the body origin above the table when the object rests."""
        if self.shape in ("box", "ellipsoid"):
            return self.size[2]
        if self.shape == "cylinder":
            return self.size[1]
        if self.shape == "sphere":
            return self.size[0]
        if self.shape == "dish":
            return DISH_BASE_HALF
        if self.shape == "squeegee":
            return BLADE_HALF_HEIGHT
        raise ValueError(f"unknown shape {self.shape!r}")

    @property
    def top_height(self) -> float:
        """Height of the object's top above the table."""
        if self.shape == "dish":
            return 2 * DISH_BASE_HALF + self.size[1]
        if self.shape == "squeegee":
            return 2 * BLADE_HALF_HEIGHT + 2 * self.size[1]
        return 2 * self.half_height

    @property
    def footprint_radius(self) -> float | None:
        """How far the object reaches from its centre across the table; None for the
        shapes grasped off their centre (a dish's rim, a squeegee's handle)."""
        if self.shape == "box":
            return float(np.hypot(self.size[0], self.size[1]))
        if self.shape == "ellipsoid":
            return max(self.size[0], self.size[1])
        if self.shape in ("cylinder", "sphere"):
            return self.size[0]
        return None

    @property
    def grasp_height(self) -> float:
        """Height of the TCP above the table when grasping."""
        if self.shape == "dish":
            return 2 * DISH_BASE_HALF + self.size[1] * 0.5
        return max(self.top_height - 0.025, self.half_height * 0.9, 0.012)

    @property
    def yaw_symmetry(self) -> float:
        """Gripper yaws equivalent under the object's symmetry (0: any yaw works)."""
        if self.shape in ("sphere", "cylinder", "squeegee"):
            return 0.0
        if self.shape == "box" and math.isclose(self.size[0], self.size[1]):
            return math.pi / 2
        return math.pi

    @property
    def footprint(self) -> float:
        """Radius of a circle on the table that holds the object."""
        if self.shape in ("box", "ellipsoid"):
            return math.hypot(self.size[0], self.size[1])
        return self.size[0]

    @property
    def rolls(self) -> bool:
        return self.shape in ("sphere", "ellipsoid")


@dataclass(frozen=True)
class ReceptacleSpec:
    """A bowl (radius, wall height) or a tray (half length, half width, wall height)."""

    key: str
    noun: str
    shape: str
    size: tuple[float, ...]
    rgba: Rgba

    @property
    def body(self) -> str:
        return f"rcp/{self.key}"

    @property
    def wall_height(self) -> float:
        return self.size[-1]

    @property
    def footprint(self) -> float:
        if self.shape == "bowl":
            return self.size[0]
        return math.hypot(self.size[0], self.size[1])

    def contains(self, local_xy: np.ndarray, margin: float = 0.0) -> bool:
        """Whether a point (in the receptacle's frame) lies over its inner floor."""
        if self.shape == "bowl":
            return float(np.hypot(*local_xy)) < self.size[0] - WALL_THICKNESS - margin
        inner = np.array(self.size[:2]) - WALL_THICKNESS - margin
        return bool(np.all(np.abs(local_xy) < inner))


DISH_BASE_HALF = 0.004
BLADE_HALF_HEIGHT = 0.012
BLADE_HALF_WIDTH = 0.014
HANDLE_RADIUS = 0.011
WALL_THICKNESS = 0.008
FLOOR_HALF = 0.003


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _add_ring(body: mujoco.MjsBody, radius: float, height: float, z0: float, rgba, **geom):
    """A ring of wall boxes approximating a cylinder wall (inner radius `radius`)."""
    segments = 16
    half_len = radius * math.tan(math.pi / segments) + WALL_THICKNESS
    r_mid = radius + WALL_THICKNESS / 2
    for k in range(segments):
        a = 2 * math.pi * k / segments
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[WALL_THICKNESS / 2, half_len, height / 2],
            pos=[r_mid * math.cos(a), r_mid * math.sin(a), z0 + height / 2],
            quat=_yaw_quat(a),
            rgba=list(rgba),
            **geom,
        )


def add_object(world: mujoco.MjsBody, obj: ObjectSpec) -> None:
    """Add a free body for `obj` to the world (placed at reset)."""
    body = world.add_body(name=obj.body, pos=[0.5, 0.0, obj.half_height])
    body.add_freejoint(name=f"{obj.body}/free")
    condim = 6 if obj.rolls else 4
    friction = [obj.friction, 0.01, 0.004 if obj.rolls else 0.0001]
    common = {"condim": condim, "friction": friction, "rgba": list(obj.rgba), "group": 0}
    if obj.shape == "dish":
        radius, rim_height = obj.size
        base = body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, DISH_BASE_HALF, 0], **common
        )
        base.mass = obj.mass * 0.6
        ring = {**common, "mass": obj.mass * 0.4 / 16}
        ring.pop("rgba")
        _add_ring(body, radius - WALL_THICKNESS, rim_height, DISH_BASE_HALF, obj.rgba, **ring)
        return
    if obj.shape == "squeegee":
        blade_half, handle_half = obj.size
        blade = body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[BLADE_HALF_WIDTH, blade_half, BLADE_HALF_HEIGHT],
            **common,
        )
        blade.mass = obj.mass * 0.6
        handle = body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[HANDLE_RADIUS, handle_half, 0],
            pos=[0, 0, BLADE_HALF_HEIGHT + handle_half],
            **common,
        )
        handle.mass = obj.mass * 0.4
        return
    kind = {
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
        "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    }[obj.shape]
    size = list(obj.size) + [0.0] * (3 - len(obj.size))
    geom = body.add_geom(type=kind, size=size, **common)
    geom.mass = obj.mass


def add_receptacle(world: mujoco.MjsBody, rcp: ReceptacleSpec) -> None:
    """Add a mocap body for `rcp` (a floor and walls), placed at reset."""
    body = world.add_body(name=rcp.body, pos=[0.5, 0.3, TABLE_Z], mocap=True)
    geom = {"condim": 4, "friction": [1.0, 0.01, 0.0001], "group": 0}
    height = rcp.wall_height
    if rcp.shape == "bowl":
        radius = rcp.size[0]
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[radius, FLOOR_HALF, 0],
            pos=[0, 0, FLOOR_HALF],
            rgba=list(rcp.rgba),
            **geom,
        )
        _add_ring(body, radius - WALL_THICKNESS, height, 0.0, rcp.rgba, **geom)
        return
    hx, hy = rcp.size[0], rcp.size[1]
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, FLOOR_HALF],
        pos=[0, 0, FLOOR_HALF],
        rgba=list(rcp.rgba),
        **geom,
    )
    t = WALL_THICKNESS / 2
    for sx, sy, half in ((hx - t, 0, [t, hy, height / 2]), (0, hy - t, [hx, t, height / 2])):
        for sign in (-1, 1):
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=half,
                pos=[sign * sx, sign * sy, height / 2],
                rgba=list(rcp.rgba),
                **geom,
            )
