"""How well a checkpoint's front end locates the task's object, per camera, on given demos.

    python -m experiments.perception CKPT DEMOS_DIR [DEMOS_DIR ...] [--wrist-relative]

Each camera's slot head (the front end's training-only read-out, model.locate_items) is
asked where the primary object is (its slot: the one whose label is the object's aux
target), step by step, and compared with the privileged labels (demo_*.aux.npy, see
sim_client.labels). Prints per camera the RMS and median error in cm over all steps,
and over the last 20 steps before the grasp closes (where a grasp's centimetre is
decided). With --wrist-relative (for a checkpoint trained so) the wrist camera's head is
scored against the object's position relative to the hand, as it was trained. Use demos
no training run saw (another collection seed) to measure generalisation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from client import schema
from client.chunking import first_close
from client.demos import aux_labels_path, demo_paths, load_demo
from model.checkpoint import load_checkpoint
from model.dataset import HAND_COLUMNS
from model.train import WRIST_CAMERA, hand_relative
from model.vision import prepare_images

APPROACH_STEPS = 20  # steps before the gripper first closes


def primary_slot(aux: np.ndarray, task_dims: int, slots: int) -> int:
    """The slot whose label is the task's primary object (aux columns 0-2) at step 0."""
    items = aux[0, task_dims : task_dims + 3 * slots].reshape(slots, 3)
    distance = np.linalg.norm(items - aux[0, :3], axis=1)
    distance[~np.isfinite(distance)] = np.inf
    return int(np.argmin(distance))


def targets(aux: np.ndarray, task_dims: int, slots: int, slot: int, relative: bool) -> np.ndarray:
    """(T, cameras, 3) where each camera's head should place the object."""
    world = aux[:, task_dims + 3 * slot : task_dims + 3 * slot + 3]
    out = np.repeat(world[:, None], len(schema.CAMERAS), axis=1)
    if relative:
        hand = task_dims + 3 * slots
        if aux.shape[1] < hand + HAND_COLUMNS:
            raise SystemExit(
                "these labels lack the hand columns: rerun python -m sim_client.labels"
            )
        items = torch.from_numpy(world[:, None].astype(np.float32))
        out[:, WRIST_CAMERA] = hand_relative(items, torch.from_numpy(aux), hand)[:, 0].numpy()
    return out


@torch.inference_mode()
def demo_errors(model, path: Path, relative: bool) -> tuple[np.ndarray, np.ndarray]:
    """(T, cameras) errors in cm of one demo, and a mask of its approach steps."""
    cfg = model.config
    demo = load_demo(path)
    aux = np.load(aux_labels_path(path), allow_pickle=False).astype(np.float32)
    slot = primary_slot(aux, cfg.aux_dim, cfg.aux_slots)
    frames = [demo[key] for key in schema.IMAGE_KEYS]
    images = torch.from_numpy(prepare_images(frames, cfg.image_size))
    located = model.locate_items(model.front_end(images))[:, :, slot].numpy()
    errors = 100 * np.linalg.norm(
        located - targets(aux, cfg.aux_dim, cfg.aux_slots, slot, relative), axis=-1
    )
    first = first_close(demo[schema.ACTIONS][:, schema.GRIPPER_INDEX])
    approach = np.zeros(len(errors), bool)
    approach[max(0, first - APPROACH_STEPS) : first] = True
    return errors, approach


def summary(errors: np.ndarray) -> dict[str, dict[str, float]]:
    return {
        camera: {
            "rms_cm": float(np.sqrt(np.mean(errors[:, c] ** 2))),
            "median_cm": float(np.median(errors[:, c])),
        }
        for c, camera in enumerate(schema.CAMERAS)
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("demos", type=Path, nargs="+", help="task folders of demo_*.npz with labels")
    p.add_argument("--wrist-relative", action="store_true",
                   help="score the wrist camera relative to the hand (as trained)")  # fmt: skip
    p.add_argument("--out", type=Path, help="also write the figures as JSON")
    args = p.parse_args(argv)
    model = load_checkpoint(args.checkpoint).model.eval()
    per_step, approach = [], []
    for folder in args.demos:
        for path in demo_paths(folder):
            errors, near = demo_errors(model, path, args.wrist_relative)
            per_step.append(errors)
            approach.append(near)
    if not per_step:
        raise SystemExit(f"no demos under {[str(d) for d in args.demos]}")
    errors, near = np.concatenate(per_step), np.concatenate(approach)
    report = {"demos": len(per_step), "steps": len(errors), "wrist_relative": args.wrist_relative,
              "all_steps": summary(errors), "approach": summary(errors[near])}  # fmt: skip
    frame = "relative to the hand" if args.wrist_relative else "in world frame"
    print(f"{args.checkpoint.name}: {len(per_step)} demos, {len(errors)} steps (wrist {frame})")
    for part in ("all_steps", "approach"):
        cells = ", ".join(f"{cam} {v['rms_cm']:.2f} ({v['median_cm']:.2f})"
                          for cam, v in report[part].items())  # fmt: skip
        print(f"  {part:<9} RMS (median) cm: {cells}")
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
