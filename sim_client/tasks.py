"""The task suite: one list that every tool (collect, run, evaluate, tests) uses.

Priming tasks are shaped like RICL's priming set ("move the <object> to the
left/right", "pick up the <object> and put it in the <receptacle>") over primitive
objects (boxes, cylinders, spheres in red/blue/green/yellow/orange/white) with
distractors. Held-out tasks are never used for priming: an unseen object (shape
and colour not in priming) with a distractor, an unseen object needing a different
grasp (a dish held at its rim), two novel motions (pushing, dragging), a changed
scene (camera poses, table colour, lighting) and a longer two-stage task.

`python -m sim_client.tasks --json` prints the suite.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass

import numpy as np

from client.schema import TASK_ID_PATTERN
from sim_client.env import FrankaEnv, Layout
from sim_client.expert import hand_yaw
from sim_client.goals import (
    WORKSPACE_X,
    WORKSPACE_Y,
    Drag,
    Goal,
    MoveSide,
    Push,
    PutIn,
    Sequence,
)
from sim_client.objects import ObjectSpec, ReceptacleSpec
from sim_client.scene import KITCHEN_STYLE, LAB_STYLE, SceneSpec, SceneStyle

PRIMING = "priming"
HELD_OUT = "held-out"

# --- objects --------------------------------------------------------------------------
RED_BLOCK = ObjectSpec("red_block", "red block", "box", (0.02, 0.02, 0.02), (0.85, 0.12, 0.1, 1))
BLUE_BLOCK = ObjectSpec("blue_block", "blue block", "box", (0.02, 0.02, 0.02), (0.1, 0.3, 0.85, 1))
GREEN_CAN = ObjectSpec(
    "green_can", "green can", "cylinder", (0.022, 0.035), (0.15, 0.6, 0.2, 1), mass=0.06
)
YELLOW_SOAP = ObjectSpec(
    "yellow_soap", "yellow soap", "box", (0.035, 0.02, 0.015), (0.95, 0.85, 0.15, 1)
)
ORANGE = ObjectSpec("orange", "orange", "sphere", (0.024,), (0.98, 0.5, 0.05, 1), mass=0.05)
WHITE_CUP = ObjectSpec(
    "white_cup", "white cup", "cylinder", (0.027, 0.03), (0.92, 0.92, 0.9, 1), mass=0.05
)
# Held-out only: shapes and colours not in priming.
PINK_EGG = ObjectSpec(
    "pink_egg", "pink egg", "ellipsoid", (0.032, 0.021, 0.021), (0.95, 0.45, 0.7, 1), mass=0.05
)
PURPLE_DISH = ObjectSpec(
    "purple_dish", "purple dish", "dish", (0.07, 0.022), (0.5, 0.2, 0.7, 1), mass=0.08
)
BROWN_BOX = ObjectSpec(
    "brown_box",
    "brown box",
    "box",
    (0.045, 0.045, 0.035),
    (0.5, 0.33, 0.18, 1),
    mass=0.2,
    friction=0.5,
)
SQUEEGEE = ObjectSpec(
    "squeegee", "squeegee", "squeegee", (0.045, 0.04), (0.1, 0.65, 0.65, 1), mass=0.08
)

BOWL = ReceptacleSpec("bowl", "bowl", "bowl", (0.085, 0.04), (0.9, 0.9, 0.88, 1))
TRAY = ReceptacleSpec("tray", "tray", "tray", (0.1, 0.075, 0.03), (0.35, 0.45, 0.55, 1))

MIN_GAP = 0.05  # between footprints at reset: room for the open fingers (7.5 cm from the TCP)
RECEPTACLE_REGION = ((0.36, 0.68), (-0.3, 0.3))


@dataclass(frozen=True)
class Task:
    """A task: scene, prompt, goal. `objects[0]` is the primary object."""

    name: str
    split: str
    prompt: str
    family: str
    objects: tuple[ObjectSpec, ...]
    receptacles: tuple[ReceptacleSpec, ...]
    goal: Goal
    style: SceneStyle = LAB_STYLE
    max_steps: int = 300  # 20 s at 15 Hz
    description: str = ""

    @property
    def scene(self) -> SceneSpec:
        return SceneSpec(objects=self.objects, receptacles=self.receptacles, style=self.style)

    @property
    def waypoints(self) -> tuple[str, ...]:
        return self.goal.waypoints

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "split": self.split,
            "prompt": self.prompt,
            "family": self.family,
        }

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        """Seeded initial positions and orientations across the table, non-overlapping."""
        for _ in range(5000):
            layout = self._try_layout(rng)
            if layout is not None:
                return layout
        raise RuntimeError(f"could not place the objects of task {self.name}")

    def _try_layout(self, rng: np.random.Generator) -> Layout | None:
        placed: list[tuple[np.ndarray, float]] = []
        layout = Layout()
        items = [(self.objects[0], self.goal.primary_region())]
        items += [(r, RECEPTACLE_REGION) for r in self.receptacles]
        items += [(o, (WORKSPACE_X, WORKSPACE_Y)) for o in self.objects[1:]]
        for item, (xr, yr) in items:
            xy = np.array([rng.uniform(*xr), rng.uniform(*yr)])
            yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
            if any(np.linalg.norm(xy - p) < item.footprint + r + MIN_GAP for p, r in placed):
                return None
            placed.append((xy, item.footprint))
            if item is self.objects[0]:
                placed += [(p, item.footprint) for p in self.goal.reserved(xy)]
            target = layout.receptacles if isinstance(item, ReceptacleSpec) else layout.objects
            target[item.key] = (float(xy[0]), float(xy[1]), yaw)
        return layout


def _move(obj: ObjectSpec, direction: str, distractors: tuple[ObjectSpec, ...]) -> Task:
    return Task(
        name=f"move-{obj.key.replace('_', '-')}-{direction}",
        split=PRIMING,
        prompt=f"move the {obj.noun} to the {direction}",
        family=f"move-{direction}",
        objects=(obj, *distractors),
        receptacles=(),
        goal=MoveSide(obj=obj, direction=direction),
        description=f"pick-and-place the {obj.noun} about 20 cm to the robot's {direction}",
    )


def _put(obj: ObjectSpec, rcp: ReceptacleSpec, distractors: tuple[ObjectSpec, ...]) -> Task:
    return Task(
        name=f"put-{obj.key.replace('_', '-')}-in-{rcp.key}",
        split=PRIMING,
        prompt=f"pick up the {obj.noun} and put it in the {rcp.noun}",
        family="pick-place",
        objects=(obj, *distractors),
        receptacles=(rcp,),
        goal=PutIn(obj=obj, rcp=rcp),
        description=f"pick up the {obj.noun} and put it in the {rcp.noun}",
    )


def _priming_tasks() -> list[Task]:
    return [
        _move(RED_BLOCK, "right", (GREEN_CAN,)),
        _move(GREEN_CAN, "right", (YELLOW_SOAP,)),
        _move(ORANGE, "right", (BLUE_BLOCK,)),
        _move(WHITE_CUP, "right", (RED_BLOCK,)),
        _move(BLUE_BLOCK, "left", (ORANGE,)),
        _move(YELLOW_SOAP, "left", (WHITE_CUP,)),
        _move(GREEN_CAN, "left", (RED_BLOCK,)),
        _move(ORANGE, "left", (YELLOW_SOAP,)),
        _put(RED_BLOCK, BOWL, (BLUE_BLOCK,)),
        _put(BLUE_BLOCK, BOWL, (ORANGE,)),
        _put(YELLOW_SOAP, BOWL, (GREEN_CAN,)),
        _put(ORANGE, BOWL, (WHITE_CUP,)),
        _put(WHITE_CUP, BOWL, (RED_BLOCK,)),
        _put(GREEN_CAN, TRAY, (BLUE_BLOCK,)),
        _put(RED_BLOCK, TRAY, (YELLOW_SOAP,)),
        # v3: the same objects in more combinations, so that no object stands for one
        # motion or one receptacle (the white cup stays out of the tray: that is the
        # changed-scene held-out task's pairing).
        _move(BLUE_BLOCK, "right", (WHITE_CUP,)),
        _move(YELLOW_SOAP, "right", (ORANGE,)),
        _move(RED_BLOCK, "left", (BLUE_BLOCK,)),
        _move(WHITE_CUP, "left", (GREEN_CAN,)),
        _put(GREEN_CAN, BOWL, (RED_BLOCK,)),
        _put(ORANGE, TRAY, (GREEN_CAN,)),
        _put(YELLOW_SOAP, TRAY, (BLUE_BLOCK,)),
        _put(BLUE_BLOCK, TRAY, (WHITE_CUP,)),
    ]


def _held_out_tasks() -> list[Task]:
    return [
        Task(
            name="put-pink-egg-in-bowl",
            split=HELD_OUT,
            prompt="pick up the pink egg and put it in the bowl",
            family="unseen-object",
            objects=(PINK_EGG, RED_BLOCK),
            receptacles=(BOWL,),
            goal=PutIn(obj=PINK_EGG, rcp=BOWL),
            description="unseen shape (ellipsoid) and colour (pink); a priming distractor",
        ),
        Task(
            name="move-purple-dish-left",
            split=HELD_OUT,
            prompt="move the purple dish to the left",
            family="unseen-grasp",
            objects=(PURPLE_DISH, ORANGE),
            receptacles=(),
            goal=MoveSide(obj=PURPLE_DISH, direction="left"),
            description="unseen object too wide to grasp across: held at its rim",
        ),
        Task(
            name="push-brown-box-right",
            split=HELD_OUT,
            prompt="push the brown box to the right",
            family="novel-motion-push",
            objects=(BROWN_BOX, GREEN_CAN),
            receptacles=(),
            goal=Push(obj=BROWN_BOX, direction="right"),
            description="push along the table with the closed gripper, never lifting the box",
        ),
        Task(
            name="drag-squeegee-right",
            split=HELD_OUT,
            prompt="drag the squeegee to the right",
            family="novel-motion-drag",
            objects=(SQUEEGEE, YELLOW_SOAP),
            receptacles=(),
            goal=Drag(obj=SQUEEGEE, direction="right"),
            description="grasp the handle and drag the blade along the table without lifting it",
        ),
        Task(
            name="kitchen-put-white-cup-in-tray",
            split=HELD_OUT,
            prompt="pick up the white cup and put it in the tray",
            family="changed-scene",
            objects=(WHITE_CUP, ORANGE),
            receptacles=(TRAY,),
            goal=PutIn(obj=WHITE_CUP, rcp=TRAY),
            style=KITCHEN_STYLE,
            description="a new scene: camera poses, table colour and lighting moved",
        ),
        Task(
            name="put-block-in-bowl-then-can-in-tray",
            split=HELD_OUT,
            prompt="put the blue block in the bowl, then put the green can in the tray",
            family="two-stage",
            objects=(BLUE_BLOCK, GREEN_CAN, ORANGE),
            receptacles=(BOWL, TRAY),
            goal=Sequence(
                stages=(
                    PutIn(obj=BLUE_BLOCK, rcp=BOWL, prefix="block_"),
                    PutIn(obj=GREEN_CAN, rcp=TRAY, prefix="can_"),
                )
            ),
            max_steps=450,
            description="two pick-and-place stages in one episode",
        ),
    ]


SUITE: tuple[Task, ...] = (*_priming_tasks(), *_held_out_tasks())
TASKS: dict[str, Task] = {t.name: t for t in SUITE}
# Every object and receptacle of the suite, in a fixed order: the slots of the aux labels
SCENE_ITEMS: tuple[str, ...] = tuple(
    sorted({item.key for t in SUITE for item in (*t.objects, *t.receptacles)})
)


def aux_labels(task: Task, env: FrankaEnv) -> np.ndarray:
    """Privileged per-step training targets (never a policy input): the goal's aux target
    (where the task's object is, where it goes), then (x, y, z) of every SCENE_ITEMS slot,
    NaN for the items not in this scene, then the TCP's (x, y, z) and the hand's yaw (so
    a wrist camera's targets can be put in the hand's frame)."""
    present = {item.key: item.body for item in (*task.objects, *task.receptacles)}
    slots = np.full((len(SCENE_ITEMS), 3), np.nan)
    for i, key in enumerate(SCENE_ITEMS):
        if key in present:
            slots[i] = env.body_pos(present[key])
    hand = [*env.tcp_pos(), hand_yaw(env)]
    return np.concatenate([task.goal.aux_target(env), slots.ravel(), hand]).astype(np.float32)


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None


def tasks_in_split(split: str) -> list[Task]:
    return [t for t in SUITE if t.split == split]


def _check_suite() -> None:
    pattern = re.compile(TASK_ID_PATTERN)
    for t in SUITE:
        assert pattern.match(t.name), f"task name {t.name!r} is not a valid server task id"
    assert len(TASKS) == len(SUITE), "duplicate task names"
    prompts = [t.prompt for t in SUITE]
    assert len(set(prompts)) == len(prompts), "duplicate prompts"


_check_suite()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="List the sim task suite.")
    parser.add_argument("--json", action="store_true", help="print a JSON list")
    parser.add_argument("--split", choices=[PRIMING, HELD_OUT], help="only this split")
    args = parser.parse_args(argv)
    tasks = [t for t in SUITE if args.split is None or t.split == args.split]
    if args.json:
        print(json.dumps([t.to_json() for t in tasks], indent=2))
        return
    for t in tasks:
        print(f"{t.split:9s} {t.family:18s} {t.name:36s} {t.prompt}")


if __name__ == "__main__":
    main()
