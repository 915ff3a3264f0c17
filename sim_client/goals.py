"""What a task asks for: success checks, ordered waypoints, and the expert's plan.

A goal sees the environment (privileged state: object poses, contacts). `begin`
records the initial conditions; `check` says which waypoints hold now; the
episode's `Progress` latches them. `plan` gives the scripted expert's phases.

Directions are the robot's: it stands at the origin facing +x, so "left" is +y.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_client import expert as ex
from sim_client.env import FrankaEnv
from sim_client.objects import (
    FLOOR_HALF,
    TABLE_Z,
    WALL_THICKNESS,
    ObjectSpec,
    ReceptacleSpec,
)
from sim_client.scene import FINGER_GEOMS

AUX_DIM = 5  # Goal.aux_target: primary object (x, y, z), where it goes (x, y)
LIFT_Z = 0.16  # TCP height for carrying
REACH_DIST = 0.035  # a finger this close to the object counts as reached
LIFTED_DZ = 0.04
MOVE_DIST = 0.20  # how far "move to the left/right" moves the object (expert)
MOVED_DIST = 0.12  # displacement that counts as moved
PUSH_DIST = 0.18
PUSH_TCP_HEIGHT = 0.022  # finger tips about 1.3 cm above the table
UP = np.array([0.0, 0.0, 1.0])
DIRECTIONS = {"left": np.array([0.0, 1.0]), "right": np.array([0.0, -1.0])}
MISS_CLEARANCE = (0.025, 0.04)  # a staged missed grasp closes this far beyond the object (m)
MISS_RISE = 0.06  # and how far it rises, closed on nothing, before the expert takes over
WORKSPACE_X = (0.38, 0.66)
WORKSPACE_Y = (-0.26, 0.26)


# --- measurements -------------------------------------------------------------------
def finger_distance(env: FrankaEnv, obj: ObjectSpec, distmax: float = 0.1) -> float:
    """Smallest distance between a finger pad and any geom of `obj`."""
    model, data = env.model, env.data
    body_id = model.body(obj.body).id
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body_id]
    best = distmax
    for finger in FINGER_GEOMS:
        fid = model.geom(finger).id
        for g in geoms:
            best = min(best, mujoco.mj_geomDistance(model, data, fid, g, distmax, None))
    return best


def grasped(env: FrankaEnv, obj: ObjectSpec) -> bool:
    return env.finger_contacts(obj.body) == 2 and env.gripper_closure > 0.05


def resting_z(obj: ObjectSpec) -> float:
    return TABLE_Z + obj.half_height


def in_receptacle(env: FrankaEnv, obj: ObjectSpec, rcp: ReceptacleSpec) -> bool:
    """Inside the receptacle's walls, low, and let go."""
    centre = env.body_pos(rcp.body)
    rot = env.body_rot(rcp.body)
    local = rot.T @ (env.body_pos(obj.body) - centre)
    low = local[2] < rcp.wall_height + obj.half_height
    return rcp.contains(local[:2]) and low and env.finger_contacts(obj.body) == 0


# --- grasp poses ----------------------------------------------------------------------
def grasp_pose(env: FrankaEnv, obj: ObjectSpec) -> tuple[np.ndarray, float]:
    """TCP position and yaw to grasp `obj` where it lies now."""
    pos = env.body_pos(obj.body)
    base_z = pos[2] - obj.half_height
    current = ex.hand_yaw(env)
    if obj.shape == "dish":
        return _rim_grasp(env, obj, pos, base_z, current)
    yaw = ex.closest_yaw(env.body_yaw(obj.body), obj.yaw_symmetry, current)
    return np.array([pos[0], pos[1], base_z + obj.grasp_height]), yaw


def _rim_grasp(env, obj, centre, base_z, current) -> tuple[np.ndarray, float]:
    """Straddle the dish's rim on the side facing the robot; fingers close radially."""
    radial = -centre[:2] / np.linalg.norm(centre[:2])
    r = obj.size[0] - WALL_THICKNESS / 2
    point = centre[:2] + r * radial
    # Fingers close along the hand's y axis = (sin yaw, -cos yaw); align it with radial.
    yaw = float(np.arctan2(-radial[0], radial[1]))
    yaw = ex.closest_yaw(yaw, np.pi, current)
    return np.array([point[0], point[1], base_z + obj.grasp_height]), yaw


# --- plans ----------------------------------------------------------------------------
def grasp_approach(
    pose: Callable[[FrankaEnv], tuple[np.ndarray, float]], names: tuple[str, str, str]
) -> tuple[list[ex.PhaseFactory], dict[str, tuple[np.ndarray, float]]]:
    """Above the TCP pose `pose(env)` (fixed when the first phase starts), down to it,
    close. Returns the phases and the memo that holds the pose for the phases after."""
    memo: dict[str, tuple[np.ndarray, float]] = {}

    def above(env: FrankaEnv) -> ex.Phase:
        pos, yaw = memo["pose"] = pose(env)
        return ex.Phase(names[0], pos + 0.1 * UP, yaw, 0.0, tol=0.012, max_ticks=70)

    def descend(env: FrankaEnv) -> ex.Phase:
        pos, yaw = memo["pose"]
        return ex.Phase(names[1], pos, yaw, 0.0, tol=0.006, max_ticks=40, max_speed=0.15)

    def close(env: FrankaEnv) -> ex.Phase:
        pos, yaw = memo["pose"]
        return ex.Phase(names[2], pos, yaw, 1.0, tol=0.02, min_ticks=7, max_ticks=12)

    return [above, descend, close], memo


def pick_phases(obj: ObjectSpec) -> list[ex.PhaseFactory]:
    """Above the object, down, close, lift."""
    approach, memo = grasp_approach(
        lambda env: grasp_pose(env, obj), ("pre_grasp", "descend", "close")
    )

    def lift(env: FrankaEnv) -> ex.Phase:
        pos, yaw = memo["pose"]
        return ex.Phase("lift", np.array([pos[0], pos[1], LIFT_Z]), yaw, 1.0, tol=0.02)

    return [*approach, lift]


def missed_grasp_phases(obj: ObjectSpec, rng: np.random.Generator) -> list[ex.PhaseFactory]:
    """A grasp that misses `obj` (one grasped at its centre): down beside it, close on
    nothing, rise a little.

    The hand goes down offset along its own x axis (the fingers close along y) past the
    object's footprint, so the open fingers straddle empty table instead of landing on it."""
    radius = obj.footprint_radius
    if radius is None:
        raise ValueError(f"{obj.key} is not grasped at its centre: no staged miss beside it")
    distance = radius + rng.uniform(*MISS_CLEARANCE)
    side = rng.choice([-1.0, 1.0])

    def beside(env: FrankaEnv) -> tuple[np.ndarray, float]:
        pos, yaw = grasp_pose(env, obj)
        return pos + side * distance * np.array([np.cos(yaw), np.sin(yaw), 0.0]), yaw

    approach, memo = grasp_approach(beside, ("miss_above", "miss_descend", "miss_close"))

    def rise(env: FrankaEnv) -> ex.Phase:
        pos, yaw = memo["pose"]
        return ex.Phase("miss_rise", pos + MISS_RISE * UP, yaw, 1.0, tol=0.015, max_ticks=30)

    return [*approach, rise]


def place_phases(obj: ObjectSpec, place_xy, floor_z: float) -> list[ex.PhaseFactory]:
    """Carry to above `place_xy(env)`, lower until the object is near `floor_z`, open, up."""
    memo: dict[str, np.ndarray] = {}

    def transport(env: FrankaEnv) -> ex.Phase:
        xy = np.asarray(place_xy(env), float)
        memo["xy"] = xy
        yaw = ex.hand_yaw(env)
        return ex.Phase("transport", np.array([*xy, LIFT_Z]), yaw, 1.0, tol=0.015, max_ticks=70)

    def lower(env: FrankaEnv) -> ex.Phase:
        z = floor_z + obj.grasp_height + 0.015
        pos = np.array([*memo["xy"], z])
        return ex.Phase("lower", pos, ex.hand_yaw(env), 1.0, tol=0.008, max_speed=0.15)

    def release(env: FrankaEnv) -> ex.Phase:
        return ex.Phase("release", env.tcp_pos(), ex.hand_yaw(env), 0.0, 0.02, 6, 10)

    def retreat(env: FrankaEnv) -> ex.Phase:
        pos = env.tcp_pos() + 0.1 * UP
        return ex.Phase("retreat", pos, ex.hand_yaw(env), 0.0, tol=0.02, max_ticks=30)

    return [transport, lower, release, retreat]


def clip_to_workspace(xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
    return np.array(
        [
            np.clip(xy[0], WORKSPACE_X[0] + margin, WORKSPACE_X[1] - margin),
            np.clip(xy[1], WORKSPACE_Y[0] - 0.04, WORKSPACE_Y[1] + 0.04),
        ]
    )


# --- goals ----------------------------------------------------------------------------
@dataclass
class Goal:
    """Base: subclasses set `waypoints` and implement check and plan."""

    waypoints: tuple[str, ...] = ()
    start: dict[str, np.ndarray] = field(default_factory=dict)

    def begin(self, env: FrankaEnv) -> None:
        """Record initial conditions (object positions) at reset."""

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        raise NotImplementedError

    def plan(self) -> list[ex.PhaseFactory]:
        raise NotImplementedError

    def primary_region(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Where the primary object's initial position is sampled (x range, y range)."""
        return WORKSPACE_X, WORKSPACE_Y

    def first_grasp(self) -> ObjectSpec | None:
        """The object the expert's plan grasps first (a staged missed grasp goes down
        beside it); None when the plan grasps nothing (a push)."""
        return None

    def miss_target(self) -> ObjectSpec | None:
        """The object a staged missed grasp goes down beside: the first one grasped, if it
        is grasped at its centre."""
        obj = self.first_grasp()
        return obj if obj is not None and obj.footprint_radius is not None else None

    def reserved(self, primary_xy: np.ndarray) -> list[np.ndarray]:
        """Points the primary object (or the hand) will pass: keep other things away."""
        return []

    def aux_target(self, env: FrankaEnv) -> np.ndarray:
        """(AUX_DIM,) privileged training target: where the primary object is now (x, y, z)
        and where it must go (x, y). model/ may regress it from the images to learn to
        locate things; no policy ever reads it."""
        raise NotImplementedError


@dataclass
class PutIn(Goal):
    """Pick up `obj` and put it in `rcp`."""

    obj: ObjectSpec = None  # type: ignore[assignment]
    rcp: ReceptacleSpec = None  # type: ignore[assignment]
    prefix: str = ""

    def __post_init__(self) -> None:
        p = self.prefix
        self.waypoints = (f"{p}reached", f"{p}grasped", f"{p}lifted", f"{p}placed")

    def begin(self, env: FrankaEnv) -> None:
        self.start["z"] = env.body_pos(self.obj.body)[2]

    def first_grasp(self) -> ObjectSpec | None:
        return self.obj

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        holding = grasped(env, self.obj)
        z = env.body_pos(self.obj.body)[2]
        return dict(
            zip(
                self.waypoints,
                (
                    finger_distance(env, self.obj) < REACH_DIST,
                    holding,
                    holding and z > self.start["z"] + LIFTED_DZ,
                    in_receptacle(env, self.obj, self.rcp),
                ),
                strict=True,
            )
        )

    def plan(self) -> list[ex.PhaseFactory]:
        floor = TABLE_Z + 2 * FLOOR_HALF
        return pick_phases(self.obj) + place_phases(
            self.obj, lambda env: env.body_pos(self.rcp.body)[:2], floor
        )

    def aux_target(self, env: FrankaEnv) -> np.ndarray:
        return np.concatenate([env.body_pos(self.obj.body), env.body_pos(self.rcp.body)[:2]])

    def done(self, env: FrankaEnv) -> bool:
        return in_receptacle(env, self.obj, self.rcp)


@dataclass
class MoveSide(Goal):
    """Move `obj` to the left or right (pick it up and set it down there)."""

    obj: ObjectSpec = None  # type: ignore[assignment]
    direction: str = "left"

    def __post_init__(self) -> None:
        self.waypoints = ("reached", "grasped", "lifted", "moved")

    def primary_region(self):
        sign = DIRECTIONS[self.direction][1]
        y = (-0.24, 0.02) if sign > 0 else (-0.02, 0.24)
        return WORKSPACE_X, y

    def reserved(self, primary_xy: np.ndarray) -> list[np.ndarray]:
        d = DIRECTIONS[self.direction]
        return [primary_xy + MOVE_DIST * d, primary_xy + MOVE_DIST / 2 * d]

    def begin(self, env: FrankaEnv) -> None:
        self.start["pos"] = env.body_pos(self.obj.body)

    def first_grasp(self) -> ObjectSpec | None:
        return self.obj

    def displacement(self, env: FrankaEnv) -> float:
        delta = env.body_pos(self.obj.body)[:2] - self.start["pos"][:2]
        return float(delta @ DIRECTIONS[self.direction])

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        holding = grasped(env, self.obj)
        pos = env.body_pos(self.obj.body)
        on_table = pos[2] < self.start["pos"][2] + 0.01 and env.finger_contacts(self.obj.body) == 0
        return {
            "reached": finger_distance(env, self.obj) < REACH_DIST,
            "grasped": holding,
            "lifted": holding and pos[2] > self.start["pos"][2] + LIFTED_DZ,
            "moved": self.displacement(env) > MOVED_DIST and on_table,
        }

    def target(self) -> np.ndarray:
        return clip_to_workspace(self.start["pos"][:2] + MOVE_DIST * DIRECTIONS[self.direction])

    def plan(self) -> list[ex.PhaseFactory]:
        return pick_phases(self.obj) + place_phases(self.obj, lambda env: self.target(), TABLE_Z)

    def aux_target(self, env: FrankaEnv) -> np.ndarray:
        return np.concatenate([env.body_pos(self.obj.body), self.target()])


@dataclass
class AlongTable(Goal):
    """Shared by the goals that move `obj` sideways while keeping it on the table."""

    obj: ObjectSpec = None  # type: ignore[assignment]
    direction: str = "right"
    side_reach = 0.2  # how far from the centre line the object may start (m)

    def primary_region(self):
        sign = DIRECTIONS[self.direction][1]
        y = (-self.side_reach, -0.02) if sign > 0 else (0.02, self.side_reach)
        return (0.42, 0.62), y

    def begin(self, env: FrankaEnv) -> None:
        self.start["pos"] = env.body_pos(self.obj.body)
        self.start["lifted"] = np.array(False)

    def first_grasp(self) -> ObjectSpec | None:
        return self.obj  # Drag grasps it; Push (below) grasps nothing

    def moved_along(self, env: FrankaEnv) -> float:
        """Distance moved in the asked direction; latches `lifted` if it left the table."""
        pos = env.body_pos(self.obj.body)
        if pos[2] > self.start["pos"][2] + 0.02:
            self.start["lifted"] = np.array(True)
        return float((pos[:2] - self.start["pos"][:2]) @ DIRECTIONS[self.direction])

    def aux_target(self, env: FrankaEnv) -> np.ndarray:
        goal = self.start["pos"][:2] + PUSH_DIST * DIRECTIONS[self.direction]
        return np.concatenate([env.body_pos(self.obj.body), goal])


@dataclass
class Push(AlongTable):
    """Push `obj` along the table to the left or right with the closed gripper."""

    def __post_init__(self) -> None:
        self.waypoints = ("reached", "touched", "pushed_halfway", "pushed")

    def first_grasp(self) -> ObjectSpec | None:
        return None

    def reserved(self, primary_xy: np.ndarray) -> list[np.ndarray]:
        d = DIRECTIONS[self.direction]
        return [primary_xy + k * PUSH_DIST / 2 * d for k in (-1, 1, 2)]

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        moved = self.moved_along(env)  # pushing, not carrying
        touching = env.in_contact("panda_link0", self.obj.body)
        return {
            "reached": finger_distance(env, self.obj) < REACH_DIST,
            "touched": touching,
            "pushed_halfway": moved > MOVED_DIST / 2,
            "pushed": moved > MOVED_DIST and not bool(self.start["lifted"]),
        }

    def plan(self) -> list[ex.PhaseFactory]:
        d = DIRECTIONS[self.direction]
        push_z = TABLE_Z + PUSH_TCP_HEIGHT
        behind = self.obj.footprint + 0.04

        def pre_push(env: FrankaEnv) -> ex.Phase:
            xy = env.body_pos(self.obj.body)[:2] - behind * d
            return ex.Phase("pre_push", np.array([*xy, 0.12]), 0.0, 1.0, 0.012, 4, 70)

        def descend(env: FrankaEnv) -> ex.Phase:
            xy = env.body_pos(self.obj.body)[:2] - behind * d
            return ex.Phase("descend", np.array([*xy, push_z]), 0.0, 1.0, 0.008, 0, 40, 0.15)

        def push(env: FrankaEnv) -> ex.Phase:
            xy = self.start["pos"][:2] + (PUSH_DIST - behind + 0.03) * d
            return ex.Phase("push", np.array([*xy, push_z]), 0.0, 1.0, 0.012, 0, 80, 0.12)

        def back_off(env: FrankaEnv) -> ex.Phase:
            pos = env.tcp_pos() - [*(0.02 * d), 0.0]
            return ex.Phase("back_off", pos, 0.0, 1.0, 0.006, 0, 10, 0.1)

        def retreat(env: FrankaEnv) -> ex.Phase:
            return ex.Phase("retreat", env.tcp_pos() + 0.1 * UP, 0.0, 1.0, 0.02, 0, 30)

        return [pre_push, descend, push, back_off, retreat]


@dataclass
class Drag(AlongTable):
    """Grasp `obj` by its handle and drag it along the table (kept on the table)."""

    side_reach = 0.22

    def __post_init__(self) -> None:
        self.waypoints = ("reached", "grasped", "dragged_halfway", "dragged")

    def reserved(self, primary_xy: np.ndarray) -> list[np.ndarray]:
        d = DIRECTIONS[self.direction]
        return [primary_xy + PUSH_DIST / 2 * d, primary_xy + PUSH_DIST * d]

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        moved = self.moved_along(env)  # dragged, not carried
        return {
            "reached": finger_distance(env, self.obj) < REACH_DIST,
            "grasped": grasped(env, self.obj),
            "dragged_halfway": moved > MOVED_DIST / 2,
            "dragged": moved > MOVED_DIST and not bool(self.start["lifted"]),
        }

    def plan(self) -> list[ex.PhaseFactory]:
        d = DIRECTIONS[self.direction]
        pick = pick_phases(self.obj)[:3]  # above, down, close: no lift

        def drag(env: FrankaEnv) -> ex.Phase:
            start = env.tcp_pos()
            xy = start[:2] + PUSH_DIST * d
            return ex.Phase(
                "drag", np.array([*xy, start[2]]), ex.hand_yaw(env), 1.0, 0.012, 0, 80, 0.12
            )

        def release(env: FrankaEnv) -> ex.Phase:
            return ex.Phase("release", env.tcp_pos(), ex.hand_yaw(env), 0.0, 0.02, 6, 10)

        def retreat(env: FrankaEnv) -> ex.Phase:
            return ex.Phase("retreat", env.tcp_pos() + 0.1 * UP, ex.hand_yaw(env), 0.0, 0.02, 0, 30)

        return [*pick, drag, release, retreat]


@dataclass
class Sequence(Goal):
    """Several goals one after the other; success = all final waypoints hold at once."""

    stages: tuple[Goal, ...] = ()

    def __post_init__(self) -> None:
        self.waypoints = tuple(w for g in self.stages for w in g.waypoints[1:])

    def primary_region(self):
        return self.stages[0].primary_region()

    def first_grasp(self) -> ObjectSpec | None:
        return self.stages[0].first_grasp()

    def begin(self, env: FrankaEnv) -> None:
        for g in self.stages:
            g.begin(env)

    def check(self, env: FrankaEnv) -> dict[str, bool]:
        out: dict[str, bool] = {}
        for g in self.stages:
            conds = g.check(env)
            out.update({w: conds[w] for w in g.waypoints[1:]})
        final = [g.waypoints[-1] for g in self.stages]
        out[final[-1]] = all(out[w] for w in final)
        return out

    def plan(self) -> list[ex.PhaseFactory]:
        return [p for g in self.stages for p in g.plan()]

    def aux_target(self, env: FrankaEnv) -> np.ndarray:
        """The first stage whose object is not in place yet."""
        for g in self.stages:
            if not (isinstance(g, PutIn) and g.done(env)):
                return g.aux_target(env)
        return self.stages[-1].aux_target(env)


class Progress:
    """Waypoints reached so far in one episode (latched), and success."""

    def __init__(self, goal: Goal, env: FrankaEnv):
        self.goal = goal
        goal.start.clear()
        goal.begin(env)
        self.reached = dict.fromkeys(goal.waypoints, False)
        self.first_step: dict[str, int] = {}

    def update(self, env: FrankaEnv) -> None:
        for name, holds in self.goal.check(env).items():
            if holds and not self.reached[name]:
                self.reached[name] = True
                self.first_step[name] = env.steps

    @property
    def success(self) -> bool:
        return self.reached[self.goal.waypoints[-1]]

    def furthest(self) -> int:
        """Index (1-based) of the furthest waypoint reached; 0 if none."""
        hits = [i + 1 for i, w in enumerate(self.goal.waypoints) if self.reached[w]]
        return max(hits, default=0)
