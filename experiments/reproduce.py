"""The paper's comparison in simulation, end to end: experiments.mastery's recipe (v3t) on
the whole suite, then the shipped checkpoint and the figures of docs/RESULTS.md.

    python -m experiments.reproduce                       # every stage, in order
    python -m experiments.reproduce --stages figures
    RICL_WORK_DIR=/big/disk python -m experiments.reproduce   # work files elsewhere

Stages (experiments.mastery's, with RECIPE; each skips what is done, training resumes):
  demos       per priming task 15 clean demos (seed 0), 15 with DART-style joint noise (seed
              2) and 15 that begin with a staged missed grasp (seed 3), from wide start poses
  train       the base VLA's first pass (v3s): its visual front end alone (2,000 steps),
              then the policy on the frozen front end's features, chunk head, 7 epochs
  train-more  that base trained on for 7 more epochs (v3t: a fresh warm-up and cosine
              schedule, the same demos and frozen front end); every later stage uses it
  gate        the base closed loop on every priming task, 10 episodes, seed 1 (initial
              conditions no demo used): the issue's "priming" figures
  ricl        RICL priming from the base: 4 neighbours retrieved by the wrist camera's
              frozen EfficientNet-Lite0 features, the interpolation layer at lambda 1 (the
              lambda whose median training weight reaches 0.5 on priming data), 1 epoch
  calibrate   the serving lambda checked on priming data no network trained on: 20 fresh
              clean demos (seed 5) of each of CALIBRATION_TASKS, the interpolated chunk's
              teacher-forced L1 over mastery.CALIBRATION_LAMBDAS; the lowest is served
  keep        the finished checkpoints -> checkpoints/base-s, base-t, ricl-t-lam1-wrist
              in the repository (to be committed; train, train-more and ricl also keep
              what they finish): a work folder may not outlive its machine, and every run restores
              what it finds there instead of training again
  in-context  every held-out task: 20 clean demos uploaded over REST to RICL and
              retrieve-and-play (same retrieval encoder and buffer), the base shown none;
              20 episodes each, seed 1, with videos
  finetune    base-finetuned and ricl-finetuned on each held-out task's 20 demos
  ablation    ricl-5demos, ricl-10demos (the in-context stage's RICL is the 20)
  no-loss     RICL on the priming tasks with another task's demos in each buffer, 10 episodes
  ship        the RICL-VLA -> checkpoints/ricl-default, serving the chunk head
  figures     docs/results.json, docs/results/*.png (calibration.png among them), rollout
              gifs, tables.md

Work files: experiments.workdir (RICL_WORK_DIR, default data/).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

from experiments import mastery
from experiments.workdir import (
    DOCS,
    EVAL,
    PYTHON,
    REPO,
    SERVERS,
    run,
    trained,
)
from sim_client import tasks as task_lib
from sim_client.collect import exit_on_sigterm

FIRST_PASS = "s"  # demos, front end and the first 7 epochs
NAME = "t"  # the base trained on from FIRST_PASS's, and everything after it
RICL_LAMBDA = 1.0
RETRIEVAL_CAMERA = "wrist"
SERVED_HEAD = "chunk"
EVAL_SEED = 1  # mastery evaluates every method from seed 1's initial conditions
GATE_EPISODES, HELD_OUT_EPISODES = 10, 20
# each stage's attempt in mastery's layout: the first pass's, or the one trained on from it
FIRST_PASS_STAGES = ("demos", "train")
FIRST_PASS_ARGS = ("--name", FIRST_PASS, "--front-end-steps", "2000")
LATER_ARGS = ("--name", NAME, "--continue-from", FIRST_PASS)
# six priming tasks, both skills, five of the six objects, both goals of each kind
CALIBRATION_TASKS = (
    "move-red-block-right", "move-green-can-left", "put-blue-block-in-bowl",
    "put-green-can-in-tray", "put-orange-in-tray", "move-white-cup-left",
)  # fmt: skip
RECIPE = (
    "--demos", "15", "--miss-demos", "15", "--freeze-front-end", "--wrist-relative",
    "--heads", SERVED_HEAD, "--head", SERVED_HEAD,
    "--epochs", "7", "--ricl-epochs", "1", "--ricl-lambda", f"{RICL_LAMBDA:g}",
    "--retrieval-camera", RETRIEVAL_CAMERA, "--context-demos", "20",
    "--calibration-tasks", *CALIBRATION_TASKS,
)  # fmt: skip
SHIPPED = REPO / "checkpoints" / "ricl-default"
# reproduce's stage -> (mastery's stage, episodes per task and method; None: evaluates none)
MASTERY_STAGES: dict[str, tuple[str, int | None]] = {
    "demos": ("demos", None),
    "train": ("train", None),
    "train-more": ("train", None),
    "gate": ("evaluate", GATE_EPISODES),
    "ricl": ("ricl", None),
    "calibrate": ("calibrate", None),
    "in-context": ("in-context", HELD_OUT_EPISODES),
    "finetune": ("finetune", HELD_OUT_EPISODES),
    "ablation": ("ablation", HELD_OUT_EPISODES),
    "no-loss": ("no-loss", GATE_EPISODES),  # the gate's initial conditions, its base beside
}
STAGES = (
    "demos",
    "train",
    "train-more",
    "gate",
    "ricl",
    "calibrate",
    "keep",
    "in-context",
    "finetune",
    "ablation",
    "no-loss",
    "ship",
    "figures",
)
# train, train-more and ricl keep what they finish, so a whole run needs no separate keep
DEFAULT_STAGES = tuple(stage for stage in STAGES if stage != "keep")
KEPT = REPO / "checkpoints"  # where keep copies the trained networks


def held_out() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.HELD_OUT)]


def priming() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.PRIMING)]


def recipe(stage: str) -> list[str]:
    names = FIRST_PASS_ARGS if stage in FIRST_PASS_STAGES else LATER_ARGS
    return [*names, *RECIPE, "--tasks", *priming(), "--unseen", *held_out()]


def ricl_name() -> str:
    """The RICL run's name in mastery's layout (NAME-lamL-CAMERA)."""
    chosen = argparse.Namespace(
        name=NAME,
        ricl_lambda=RICL_LAMBDA,
        retrieval_camera=RETRIEVAL_CAMERA,
        ricl_residual=False,
        ricl_chunk_head="hidden",
        object_cue=False,
        ricl_no_interpolation=False,
    )
    return mastery.ricl_name(chosen)


def ricl_checkpoint() -> Path:
    return mastery.checkpoint(ricl_name(), "ricl")


def results_dirs() -> dict[str, Path]:
    """Where mastery writes each result: the gate, the held-out comparison (finetuned and
    ablation methods merged into it), no-loss, and the RICL server's buffers."""
    return {
        "gate": EVAL / f"mastery-{NAME}",
        "main": EVAL / f"in-context-{ricl_name()}",
        "no-loss": EVAL / f"no-loss-{ricl_name()}",
        "buffers": SERVERS / f"in-context-{ricl_name()}-ricl",
    }


def mastery_args(stage: str) -> list[str]:
    mastery_stage, episodes = MASTERY_STAGES[stage]
    extra = ["--episodes", str(episodes)] if episodes else []
    if stage == "in-context":
        extra += ["--video", "gif"]
    return [*recipe(stage), *extra, "--stages", mastery_stage]


def kept_checkpoints() -> list[Path]:
    """The trainings worth keeping: the base VLA's two passes (the second starts from the
    first) and the RICL-VLA primed from the second."""
    return [mastery.checkpoint(FIRST_PASS), mastery.checkpoint(NAME), ricl_checkpoint()]


def copy_checkpoint(source: Path, target: Path) -> None:
    """A finished checkpoint's files (not its optimiser state), replaced whole."""
    staging = target.with_name(target.name + ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging)
    shutil.rmtree(target, ignore_errors=True)
    staging.rename(target)


def stage_keep() -> None:
    """Each finished network copied into the repository (the base as soon as it is trained:
    a run cut short before RICL is done keeps it); nothing finished is an error."""
    finished = [ckpt for ckpt in kept_checkpoints() if trained(ckpt)]
    if not finished:
        raise SystemExit("no finished training run; nothing to keep (run the train stage)")
    for ckpt in finished:
        copy_checkpoint(ckpt, KEPT / ckpt.name)
        print(f"kept {ckpt} in {KEPT / ckpt.name}: commit it", file=sys.stderr)


def restore_kept() -> None:
    """Checkpoints kept in the repository stand in for a work folder that lost them."""
    for ckpt in kept_checkpoints():
        if not trained(ckpt) and trained(KEPT / ckpt.name):
            copy_checkpoint(KEPT / ckpt.name, ckpt)
            print(f"restored {ckpt} from {KEPT / ckpt.name}", file=sys.stderr)


def stage_ship() -> None:
    source = ricl_checkpoint()
    if not trained(source):
        raise SystemExit(f"{source} is not a finished training run; run the ricl stage")
    staging = SHIPPED.with_name(SHIPPED.name + ".new")
    copy_checkpoint(source, staging)
    run([PYTHON, "-m", "model.train", "serve", str(staging), "--head", SERVED_HEAD, "--reason",
         "v3t: the recipe trains the chunk head only (experiments.reproduce)"], "ship")  # fmt: skip
    shutil.rmtree(SHIPPED, ignore_errors=True)
    staging.rename(SHIPPED)


def stage_figures() -> None:
    from experiments import figures

    dirs = results_dirs()
    figures.make_all(
        main=dirs["main"],
        no_loss=dirs["no-loss"],
        gate=dirs["gate"],
        docs=DOCS,
        server_data_dir=dirs["buffers"],
        encoder_spec=mastery.retrieval_encoder(
            argparse.Namespace(retrieval_camera=RETRIEVAL_CAMERA)
        ),
        eval_seed=EVAL_SEED,
        no_loss_tasks=tuple(priming()),
        serving={"serve_head": SERVED_HEAD, "schedule": "chunk"},
    )
    if trained(ricl_checkpoint()) and (record := figures.latest_calibration(ricl_checkpoint())):
        figures.plot_calibration(record, DOCS / "results" / "calibration.png")


def run_stage(stage: str) -> None:
    if stage in MASTERY_STAGES:
        mastery.main(mastery_args(stage))
        if MASTERY_STAGES[stage][0] in ("train", "ricl", "calibrate"):
            stage_keep()  # a network is kept the moment it is trained or calibrated
    elif stage == "keep":
        stage_keep()
    elif stage == "ship":
        stage_ship()
    else:
        stage_figures()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(DEFAULT_STAGES))
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    restore_kept()
    for stage in args.stages:
        started = time.perf_counter()
        print(f"== {stage}", file=sys.stderr, flush=True)
        run_stage(stage)
        print(f"== {stage}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    exit_on_sigterm()  # its servers and commands stop with it
    raise SystemExit(main())
