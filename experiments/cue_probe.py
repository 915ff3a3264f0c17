"""How well the object cue (model.cue) locates a task's object: a ridge read-out, demos left out.

    python -m experiments.cue_probe --group NAME=DIR[,DIR ...] [--group ...]
        [--chroma-sigmas 0.02 0.03 0.04] [--image-size 96] [--out F.json]

Each group is one or more task folders (demo_*.npz with their .aux.npy labels): one task, or
every priming task of one object. Each demo's steps before its first gripper close are
searched with the grasp colour of the next demo of the group (as a query is searched with its
neighbour's), in the front end's input frames; a ridge, quadratic in the top and side
cameras' cues, reads the object's table (x, y) off them, fitted on 4/5 of the demos and
scored on the rest (5 folds by demo). Reported per group and chroma sigma: the median error
in cm, and the spread (median distance of the object from its mean position), which is what
a read-out that learned nothing would score.

The sigma sweep is for choosing model.cue.CHROMA_SIGMA on priming demos, not held-out ones.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.chunking import first_close
from client.demos import aux_labels_path
from client.schema import GRIPPER_INDEX, IMAGE_KEYS
from model import cue
from model.vision import prepare_images

OBJECT_XY = slice(0, 2)  # the aux labels' primary object (sim_client.labels)
FOLDS = 5
RIDGE = 1e-3


@dataclass
class Demo:
    frames: np.ndarray  # (T, cameras, S, S, 3) uint8, the front end's input
    gripper: np.ndarray  # (T,)
    object_xy: np.ndarray  # (T, 2)


def load_group(folders: list[Path], image_size: int) -> list[Demo]:
    demos = []
    files = [f for folder in folders for f in sorted(folder.glob("demo_*.npz"))]
    for f in tqdm(files, desc="demos", unit="demo"):
        labels = aux_labels_path(f)
        if not labels.is_file():
            continue
        with np.load(f, allow_pickle=False) as d:
            frames = prepare_images([d[key] for key in IMAGE_KEYS], image_size)
            gripper = d["actions"][:, GRIPPER_INDEX]
        aux = np.load(labels, allow_pickle=False)
        demos.append(Demo(frames, gripper, aux[:, OBJECT_XY]))
    return demos


def quadratic(cues: np.ndarray) -> np.ndarray:
    """(N, 3) cue (x, y, share) -> (N, 6) ridge features."""
    x, y, share = cues.T
    return np.stack([x, y, x * x, y * y, x * y, share], 1)


def ridge_error_cm(features: np.ndarray, targets: np.ndarray, groups: np.ndarray) -> float:
    """Median read-out error (cm) over FOLDS folds of whole demos."""
    errors = []
    for fold in range(FOLDS):
        test = groups % FOLDS == fold
        if not test.any() or test.all():
            continue
        mean, std = features[~test].mean(0), features[~test].std(0) + 1e-6
        a, b = (features[~test] - mean) / std, (features[test] - mean) / std
        offset = targets[~test].mean(0)
        weights = np.linalg.solve(
            a.T @ a + RIDGE * len(a) * np.eye(a.shape[1]), a.T @ (targets[~test] - offset)
        )
        errors.append(np.linalg.norm(b @ weights + offset - targets[test], axis=1))
    return 100 * float(np.median(np.concatenate(errors)))


def probe(demos: list[Demo], chroma_sigma: float) -> dict[str, float | int]:
    colours = [cue.grasp_colours(d.frames[:, cue.WRIST], d.gripper, chroma_sigma) for d in demos]
    cues, targets, groups = [], [], []
    for i, demo in enumerate(demos):
        colour = colours[(i + 1) % len(demos)][0]  # another demo's first grasp
        before = first_close(demo.gripper)
        if before in (0, len(demo.gripper)) or not np.isfinite(colour).all():
            continue
        found = cue.locate(
            demo.frames[:before], np.broadcast_to(colour, (before, 1, 3)), chroma_sigma
        )
        cues.append(found[:, 0])
        targets.append(demo.object_xy[:before])
        groups.append(np.full(before, i))
    if not cues:
        return {"demos": len(demos), "steps": 0}
    found, xy, group = np.concatenate(cues), np.concatenate(targets), np.concatenate(groups)
    top, side = quadratic(found[:, 0]), quadratic(found[:, 1])
    return {
        "demos": len(demos),
        "steps": len(xy),
        "spread_cm": 100 * float(np.median(np.linalg.norm(xy - xy.mean(0), axis=1))),
        "top_cm": ridge_error_cm(top, xy, group),
        "top_side_cm": ridge_error_cm(np.concatenate([top, side], 1), xy, group),
    }


def parse_group(text: str) -> tuple[str, list[Path]]:
    name, sep, folders = text.partition("=")
    if not sep or not folders:
        raise argparse.ArgumentTypeError(f"--group wants NAME=DIR[,DIR ...], got {text!r}")
    return name, [Path(f) for f in folders.split(",")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--group", type=parse_group, action="append", required=True)
    p.add_argument("--chroma-sigmas", type=float, nargs="+", default=[cue.CHROMA_SIGMA])
    p.add_argument("--image-size", type=int, default=96, help="the front end's input side")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    results: dict[str, dict[str, dict[str, float | int]]] = {}
    print("| group | chroma sigma | demos | spread cm | top cm | top + side cm |")
    print("|---|---|---|---|---|---|")
    for name, folders in args.group:
        demos = load_group(folders, args.image_size)
        results[name] = {}
        for sigma in args.chroma_sigmas:
            row = results[name][f"{sigma:g}"] = probe(demos, sigma)
            cells = [
                f"{row.get(k, float('nan')):.1f}" for k in ("spread_cm", "top_cm", "top_side_cm")
            ]
            print(
                f"| {name} | {sigma:g} | {row['demos']} | " + " | ".join(cells) + " |", flush=True
            )
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
