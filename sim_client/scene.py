"""Build the MuJoCo model: a Franka Panda with its hand on a table, three cameras, objects.

Robot facts follow ../shared/notes/mujoco-franka.md: integrated-velocity actuators on
the 7 arm joints (ctrl[0:7], rad/s), the hand's tendon actuator last (ctrl[7]),
timestep 1/(15*33) s, implicitfast, elliptic cones, armature 0.1, simplified visual
meshes (group 2) over the original collision meshes (group 3, not rendered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from client.schema import CONTROL_HZ
from sim_client import assets
from sim_client.objects import TABLE_Z, ObjectSpec, ReceptacleSpec, add_object, add_receptacle

SUBSTEPS = 33  # physics steps per control step
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("hand/panda_finger_joint1", "hand/panda_finger_joint2")
FINGER_GEOMS = ("hand/panda_leftfinger_collision", "hand/panda_rightfinger_collision")
FINGER_TRAVEL = 0.04  # metres per finger, fully open
# Panda joint velocity limits (rad/s) and torque limits (N m).
JOINT_VEL_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
JOINT_TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
HOME_QPOS = np.array([0.0, -0.6, 0.0, -2.4, 0.0, 1.8, math.pi / 4])
ARM_KP = 2000.0
WRIST_TILT_DEG = 25.0
WRIST_CAMERA_POS = (0.07, 0.0, 0.01)
TABLE_FRICTION = 0.8
VISUAL_GROUP = 2
COLLISION_GROUP = 3


@dataclass(frozen=True)
class CameraPose:
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 55.0


@dataclass(frozen=True)
class SceneStyle:
    """What a changed scene changes: camera poses, table colour, lighting."""

    name: str = "lab"
    table_rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.30, 1.0)
    floor_rgba: tuple[float, float, float, float] = (0.35, 0.35, 0.38, 1.0)
    light_pos: tuple[float, float, float] = (0.4, 0.0, 2.0)
    light_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    light_diffuse: tuple[float, float, float] = (0.8, 0.8, 0.8)
    ambient: tuple[float, float, float] = (0.35, 0.35, 0.35)
    sky_top: tuple[float, float, float] = (0.62, 0.66, 0.72)
    sky_bottom: tuple[float, float, float] = (0.3, 0.3, 0.32)
    top_camera: CameraPose = CameraPose((0.98, 0.0, 0.78), (0.47, 0.0, 0.0), 56.0)
    side_camera: CameraPose = CameraPose((0.5, -0.72, 0.48), (0.5, 0.0, 0.05), 58.0)


LAB_STYLE = SceneStyle()
KITCHEN_STYLE = SceneStyle(
    name="kitchen",
    table_rgba=(0.82, 0.84, 0.86, 1.0),
    floor_rgba=(0.25, 0.22, 0.2, 1.0),
    light_pos=(0.9, 0.6, 1.6),
    light_dir=(-0.45, -0.35, -0.82),
    light_diffuse=(0.95, 0.85, 0.7),
    ambient=(0.25, 0.25, 0.3),
    sky_top=(0.85, 0.8, 0.7),
    sky_bottom=(0.4, 0.35, 0.3),
    top_camera=CameraPose((1.05, 0.25, 0.95), (0.5, -0.02, 0.0), 60.0),
    side_camera=CameraPose((0.35, -0.8, 0.65), (0.52, 0.05, 0.05), 62.0),
)


@dataclass(frozen=True)
class SceneSpec:
    """Everything that fixes one compiled model."""

    objects: tuple[ObjectSpec, ...] = ()
    receptacles: tuple[ReceptacleSpec, ...] = ()
    style: SceneStyle = field(default_factory=SceneStyle)


def look_at_xyaxes(pos, target) -> list[float]:
    """Camera xyaxes so that the camera at `pos` looks at `target` with z up."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return [*right, *up]


def _split_visual_and_collision(body: mujoco.MjsBody, spec: mujoco.MjSpec) -> None:
    """Move original mesh geoms to the collision group; add simplified coloured copies."""
    parts = assets.visual_parts()
    for geom in list(body.geoms):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        prefix, _, mesh_name = geom.meshname.rpartition("/")
        prefix = f"{prefix}/" if prefix else ""
        visual_only = geom.contype == 0 and geom.conaffinity == 0
        for k, part in enumerate(parts[mesh_name]):
            name = f"{prefix}{mesh_name}_visual{k}"
            if spec.mesh(name) is None:
                spec.add_mesh(name=name, file=str(part.obj_path))
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=name,
                pos=geom.pos,
                quat=geom.quat,
                rgba=list(part.rgba),
                contype=0,
                conaffinity=0,
                group=VISUAL_GROUP,
                mass=0,
                density=0,
            )
        if visual_only:
            spec.delete(geom)
        else:
            geom.group = COLLISION_GROUP
            geom.rgba = [0.5, 0.5, 0.5, 0.0]
    for child in body.bodies:
        _split_visual_and_collision(child, spec)


def _add_arm_actuators(spec: mujoco.MjSpec) -> None:
    for i, joint_name in enumerate(ARM_JOINTS):
        joint = spec.joint(joint_name)
        joint.armature = 0.1
        joint.damping = np.maximum(joint.damping, 0.0)  # joint 6 ships with a negative one
        act = spec.add_actuator(name=f"vel_{joint_name}", target=joint_name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_intvelocity(kp=ARM_KP, dampratio=1.0, inheritrange=True)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-JOINT_VEL_LIMITS[i], JOINT_VEL_LIMITS[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-JOINT_TORQUE_LIMITS[i], JOINT_TORQUE_LIMITS[i]]


def _robot_spec() -> mujoco.MjSpec:
    asset_dir = assets.panda_asset_dir()
    arm = mujoco.MjSpec.from_file(str(asset_dir / "panda.xml"))
    hand = mujoco.MjSpec.from_file(str(asset_dir / "panda_hand.xml"))
    arm.meshdir = str(asset_dir)
    hand.meshdir = str(asset_dir)
    _add_arm_actuators(arm)  # before the hand, so ctrl[0:7] = arm and ctrl[7] = gripper
    link8 = arm.body("panda_link8")
    mount = link8.add_frame(quat=[math.cos(-math.pi / 8), 0.0, 0.0, math.sin(-math.pi / 8)])
    mount.attach_body(hand.body("panda_hand"), "hand/", "")
    _split_visual_and_collision(arm.worldbody, arm)
    return arm


def _add_cameras(spec: mujoco.MjSpec, style: SceneStyle) -> None:
    for name, pose in (("top", style.top_camera), ("side", style.side_camera)):
        spec.worldbody.add_camera(
            name=name,
            pos=list(pose.pos),
            xyaxes=look_at_xyaxes(pose.pos, pose.target),
            fovy=pose.fovy,
        )
    hand = spec.body("hand/panda_hand")
    # Mounted beside the hand, looking along the fingers, like DROID's wrist camera.
    tilt = math.radians(WRIST_TILT_DEG)
    c, s = math.cos(tilt), math.sin(tilt)
    # Image up = away from the fingers (hand +x), view tilted toward the hand axis.
    hand.add_camera(name="wrist", pos=list(WRIST_CAMERA_POS), xyaxes=[0, 1, 0, c, 0, s], fovy=80.0)


def _add_table_and_lights(spec: mujoco.MjSpec, style: SceneStyle) -> None:
    world = spec.worldbody
    spec.add_texture(
        name="backdrop",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=list(style.sky_top),
        rgb2=list(style.sky_bottom),
        width=64,
        height=64,
    )
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3, 3, 0.1],
        pos=[0, 0, TABLE_Z - 0.75],
        rgba=list(style.floor_rgba),
    )
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.55, 0.7, 0.375],
        pos=[0.35, 0.0, TABLE_Z - 0.375],
        rgba=list(style.table_rgba),
        friction=[TABLE_FRICTION, 0.01, 0.0001],
        condim=4,
    )
    world.add_light(
        name="key",
        pos=list(style.light_pos),
        dir=list(style.light_dir),
        diffuse=list(style.light_diffuse),
        specular=[0.2, 0.2, 0.2],
        castshadow=False,
    )
    spec.visual.headlight.ambient = list(style.ambient)
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]


def _set_options(spec: mujoco.MjSpec) -> None:
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480


def build_spec(scene: SceneSpec) -> mujoco.MjSpec:
    """The full scene as an MjSpec (compile with `.compile()`)."""
    spec = _robot_spec()
    spec.modelname = "ricl_franka"
    _set_options(spec)
    _add_table_and_lights(spec, scene.style)
    _add_cameras(spec, scene.style)
    for rcp in scene.receptacles:
        add_receptacle(spec.worldbody, rcp)
    for obj in scene.objects:
        add_object(spec.worldbody, obj)
    return spec


def build_model(scene: SceneSpec) -> mujoco.MjModel:
    return build_spec(scene).compile()
