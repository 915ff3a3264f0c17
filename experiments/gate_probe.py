"""How often a gated RICL-VLA's context gate (model.gate) follows the demos, per task,
teacher-forced on a folder of demos: each step retrieving from its own task's other demos
(as served: the checkpoint's index), and from one other task's demos under its own prompt.

    python -m experiments.gate_probe CKPT --demos DIR [--steps-per-task 200] [--others DIR2]

On held-out tasks' demos the first share is what the gate does for a new task taught with
them (it should follow); the second, what it does when a buffer holds the wrong demos.
``--others DIR2``: the other task's demos come from DIR2's tasks (say, held-out tasks' demos
under a priming task's prompt: wrong demos of objects the gate never saw).
Writes a JSON report beside printing a table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from experiments.workdir import CACHE
from model.checkpoint import load_checkpoint
from model.data import load_demos, read_task
from model.encoders import make_encoder
from model.gate import THRESHOLD
from model.train import served_training_set
from model.train_gate import GateData

RUNTIME = "onnxruntime"


@torch.no_grad()
def follow_shares(
    ckpt_path: Path, demos_dir: Path, steps_per_task: int, seed: int, others: Path | None = None
) -> dict:
    ckpt = load_checkpoint(ckpt_path)
    if ckpt.model.context_gate is None:
        raise SystemExit(f"{ckpt_path} has no context gate (model.train gate makes one)")
    encoder = make_encoder(ckpt.meta.encoder_spec, RUNTIME)
    probed = {read_task(p)[0] for p in sorted(demos_dir.iterdir()) if (p / "task.json").is_file()}
    folders = [demos_dir] if others is None else [demos_dir, others]
    demos = load_demos(folders, encoder, ckpt.config.image_size, CACHE)
    data = served_training_set(demos, ckpt, seed)
    # the gate reads no front-end features: the neighbours' are left as zeros, not computed
    cfg = ckpt.config
    data.features = np.zeros((len(data), cfg.cameras, cfg.feature_dim), np.float16)
    gate_data = GateData(data, np.zeros((1, ckpt.config.prompt_dim), np.float32))
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    tasks = sorted({d.task_id for d in demos})
    among = None if others is None else [i for i, t in enumerate(tasks) if t not in probed]
    report = {}
    for index, task in enumerate(tasks):
        if task not in probed:
            continue
        rows = np.flatnonzero(data.task_of_row == index)
        rows = rng.choice(rows, min(steps_per_task, len(rows)), replace=False)
        own, other, _ = gate_data.batches(rows, generator, among)
        report[task] = {
            "steps": len(rows),
            "follows_own_demos": _share(ckpt.model, own.context),
            "follows_other_tasks_demos": _share(ckpt.model, other.context),
        }
    return report


def _share(model: torch.nn.Module, context) -> float:
    follow = model.gate_logits(context).sigmoid() >= THRESHOLD
    return float(follow.float().mean())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m experiments.gate_probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--demos", required=True, type=Path, help="DIR/<task>/demo_*.npz")
    p.add_argument("--steps-per-task", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--others", type=Path, help="the other tasks' demos (default: DIR's)")
    p.add_argument("--out", type=Path, help="JSON report (default: print only)")
    a = p.parse_args(argv)
    report = follow_shares(a.checkpoint, a.demos, a.steps_per_task, a.seed, a.others)
    print("| task | steps | follows its own demos | follows another task's |")
    print("|---|---|---|---|")
    for task, row in report.items():
        print(f"| {task} | {row['steps']} | {row['follows_own_demos']:.2f} | "
              f"{row['follows_other_tasks_demos']:.2f} |")  # fmt: skip
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
