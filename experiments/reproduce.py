"""The paper's comparison in simulation, end to end: experiments.mastery's recipe (v3t) for the
base VLA and the RICL-VLA's transformer, the object-cue head (v3r-cue) trained onto it and
served, then the shipped checkpoint and the figures of docs/RESULTS.md.

    python -m experiments.reproduce                       # every stage, in order
    python -m experiments.reproduce --stages figures
    RICL_WORK_DIR=/big/disk python -m experiments.reproduce   # work files elsewhere

Stages (experiments.mastery's, with RECIPE up to keep and CUE_RECIPE after it; each skips
what is done, training resumes):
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
  keep        the finished checkpoints -> checkpoints/base-s, base-t, ricl-t-lam1-wrist and
              ricl-r-lam1-wrist-rel-cue-noint in the repository (to be committed; train,
              train-more, ricl and cue also keep what they finish): a work folder may not
              outlive its machine, and every run restores what it finds there instead of
              training again
  cue-demos   the cue head's reduced priming set: 5 demos per task and set (demos/r-*, the
              same seeds as demos')
  cue         the cue head (v3r-cue): a relative chunk head that reads the object cue
              (model.cue), trained alone onto ricl's network for 20 epochs, served
              without the interpolation layer (with it, replay; measured in
              docs/RESULTS.md) and with each task's index leaving out every demo's steps
              after its last release (RICL_INDEX_FINISHED_STEPS=false; the cue stages'
              evaluations *-unfin)
  context-gate  the served RICL-VLA: the cue head with a context gate (model.gate) over
              the base (v3t), trained on the same demos; where it says a task's demos do
              not show what the prompt asks, the base's chunk is served
  in-context  every held-out task: 20 clean demos uploaded over REST to RICL and
              retrieve-and-play (same retrieval encoder and buffer, both without the
              finished steps), the base (v3t) shown
              none; 20 episodes each, seed 1, with videos
  finetune    base-finetuned and ricl-finetuned on each held-out task's 20 demos
  ablation    ricl-5demos, ricl-10demos (the in-context stage's RICL is the 20)
  no-loss     RICL on the priming tasks with another task's demos in each buffer, 10 episodes
  ship        the gated cue head's RICL-VLA -> checkpoints/ricl-default, serving its chunk head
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
GATE_NOVEL_COLOURS = 0.5  # model.train gate --novel-colours: chosen in docs/RESULTS.md
# the served head: trained onto ricl's network from a reduced priming set (CUE_NAME's demos),
# compared with RECIPE's base
CUE_NAME = "r"
CUE_RECIPE = (
    "--name", CUE_NAME, "--base", NAME, "--demos", "5", "--miss-demos", "5",
    "--freeze-front-end", "--wrist-relative", "--heads", SERVED_HEAD, "--head", SERVED_HEAD,
    "--ricl-epochs", "20", "--ricl-lambda", f"{RICL_LAMBDA:g}",
    "--retrieval-camera", RETRIEVAL_CAMERA, "--context-demos", "20",
    "--ricl-chunk-head", "relative", "--object-cue", "--ricl-no-interpolation",
    "--unfinished-index", "--context-gate", "--gate-novel-colours", f"{GATE_NOVEL_COLOURS:g}",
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
    "cue-demos": ("demos", None),
    "cue": ("ricl", None),
    "context-gate": ("context-gate", None),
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
    "cue-demos",
    "cue",
    "context-gate",
    "in-context",
    "finetune",
    "ablation",
    "no-loss",
    "ship",
    "figures",
)
# the stages run with CUE_RECIPE (the others with RECIPE)
CUE_STAGES = (
    "cue-demos", "cue", "context-gate", "in-context", "finetune", "ablation", "no-loss",
)  # fmt: skip
# train, train-more, ricl and cue keep what they finish, so a whole run needs no separate keep
DEFAULT_STAGES = tuple(stage for stage in STAGES if stage != "keep")
KEPT = REPO / "checkpoints"  # where keep copies the trained networks


def held_out() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.HELD_OUT)]


def priming() -> list[str]:
    return [t.name for t in task_lib.tasks_in_split(task_lib.PRIMING)]


def recipe(stage: str) -> list[str]:
    if stage in CUE_STAGES:
        source = ["--ricl-source", transformer_checkpoint().name]
        return [*CUE_RECIPE, *source, "--tasks", *priming(), "--unseen", *held_out()]
    names = FIRST_PASS_ARGS if stage in FIRST_PASS_STAGES else LATER_ARGS
    return [*names, *RECIPE, "--tasks", *priming(), "--unseen", *held_out()]


def ricl_name(cue: bool = False, gated: bool = True) -> str:
    """A RICL run's name in mastery's layout: RECIPE's (NAME-lamL-CAMERA), or with ``cue``
    CUE_RECIPE's (CUE_NAME-lamL-CAMERA-rel-cue-noint-gate-ncP; without ``gated`` the cue
    head the context gate is added to, ...-noint)."""
    chosen = argparse.Namespace(
        name=CUE_NAME if cue else NAME,
        ricl_lambda=RICL_LAMBDA,
        retrieval_camera=RETRIEVAL_CAMERA,
        ricl_residual=False,
        ricl_chunk_head="relative" if cue else "hidden",
        object_cue=cue,
        cue_dropout=0.0,
        ricl_no_interpolation=cue,
        ricl_unfinished_index=False,
        context_gate=cue and gated,
        gate_novel_colours=GATE_NOVEL_COLOURS,
    )
    return mastery.ricl_name(chosen)


def transformer_checkpoint() -> Path:
    """RECIPE's RICL-VLA (v3t): the transformer the served head is trained onto."""
    return mastery.checkpoint(ricl_name(), "ricl")


def ricl_checkpoint() -> Path:
    """The served RICL-VLA: CUE_RECIPE's, its cue head gated over the base."""
    return mastery.checkpoint(ricl_name(cue=True), "ricl")


def cue_checkpoint() -> Path:
    """The cue head the context gate is added to."""
    return mastery.checkpoint(ricl_name(cue=True, gated=False), "ricl")


def results_dirs() -> dict[str, Path]:
    """Where mastery writes each result: the gate, the held-out comparison (finetuned and
    ablation methods merged into it), no-loss, and the RICL server's buffers."""
    served_as = argparse.Namespace(
        unfinished_index="--unfinished-index" in CUE_RECIPE,
        context_from=None,
        eval_seed=mastery.EVAL_SEED,
        state_weight=None,
    )
    served = ricl_name(cue=True) + mastery.eval_tag(served_as)
    return {
        "gate": EVAL / f"mastery-{NAME}",
        "main": EVAL / f"in-context-{served}",
        "no-loss": EVAL / f"no-loss-{served}",
        "buffers": SERVERS / f"in-context-{served}-ricl",
    }


def mastery_args(stage: str) -> list[str]:
    mastery_stage, episodes = MASTERY_STAGES[stage]
    extra = ["--episodes", str(episodes)] if episodes else []
    if stage == "in-context":
        extra += ["--video", "gif"]
    return [*recipe(stage), *extra, "--stages", mastery_stage]


def kept_checkpoints() -> list[Path]:
    """The trainings worth keeping: the base VLA's two passes (the second starts from the
    first), the RICL-VLA primed from the second and the cue head trained onto that (the
    served network, gated, is checkpoints/ricl-default; its gate trains in minutes)."""
    return [
        mastery.checkpoint(FIRST_PASS),
        mastery.checkpoint(NAME),
        transformer_checkpoint(),
        cue_checkpoint(),
    ]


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


def restore_gate() -> None:
    """The gate's committed record (docs/results/mastery-NAME, the base's priming-task cells)
    stands in for a work folder that lost it, as the kept base does for its checkpoint; the
    gate stage measures it again when asked."""
    gate, record = results_dirs()["gate"], DOCS / "results" / f"mastery-{NAME}"
    if not (gate / "results.json").is_file() and (record / "results.json").is_file():
        shutil.copytree(record, gate, dirs_exist_ok=True)
        print(f"restored {gate} from {record}", file=sys.stderr)


def stage_ship() -> None:
    source = ricl_checkpoint()
    if not trained(source):
        raise SystemExit(f"{source} is not a finished training run; run the cue and "
                         "context-gate stages")  # fmt: skip
    staging = SHIPPED.with_name(SHIPPED.name + ".new")
    copy_checkpoint(source, staging)
    run([PYTHON, "-m", "model.train", "serve", str(staging), "--head", SERVED_HEAD,
         "--index-finished", "no", "--reason",
         "v3r-cue-gate: a relative chunk head reading the object cue, no interpolation "
         "layer, gated over the base where a task's demos do not show its prompt's task; "
         "the index without demos' finished steps, which pre-grasp queries mistook for "
         "the approach (experiments.reproduce)"], "ship")  # fmt: skip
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
    # lambda was calibrated for the transformer's interpolation layer; the served head has none
    transformer = transformer_checkpoint()
    if trained(transformer) and (record := figures.latest_calibration(transformer)):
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
    restore_gate()
    for stage in args.stages:
        started = time.perf_counter()
        print(f"== {stage}", file=sys.stderr, flush=True)
        run_stage(stage)
        print(f"== {stage}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    exit_on_sigterm()  # its servers and commands stop with it
    raise SystemExit(main())
