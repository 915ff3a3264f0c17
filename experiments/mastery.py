"""Can the base network master a few priming tasks? A small, restartable check of the gate.

    RICL_WORK_DIR=DIR python -m experiments.mastery --name g --tasks put-red-block-in-bowl \
        [--demos 60] [--home-noise 0.3] [--epochs 8] [--threads 2] [--episodes 10] \
        [--stages demos train evaluate] [--unseen TASK ...] [--context-demos 20]

The base gate (issue 11) asks for >= 70 % on all 23 priming tasks; on 2 CPU cores one
attempt at it takes most of a day. This runs the same recipe on a few tasks, in well
under two hours, to tell whether the network can learn a task at all before the whole
suite is spent on it:

  demos     sim_client.collect: per task DEMOS clean expert demos (seed 0) and DEMOS with
            DART-style joint noise 0.08 (seed 2), the arm starting HOME_NOISE rad (per
            joint, uniform) from home: wide starts keep the joints from telling the network
            where the reach goes (v3c's shortcut); --miss-demos N more noisy ones (seed 3)
            that each begin with a staged missed grasp, recorded with the expert's recovery
  train     model.train prime --base on them (float32 where the CPU has no native bf16);
            --front-end-steps N trains the front end alone first (slot loss), and
            --freeze-front-end then trains the policy on its cached features, ~10x faster a step
  evaluate  the base served (--head, default chunk), closed loop, seed 1 (initial conditions no demo
            used), the same start-pose spread; sim_client.evaluate's results.json/.md
  ricl      model.train prime --init-from the base on the same demos: the RICL-VLA (4 retrieved
            neighbours in context, the interpolation layer), with RICL's wrong-prompt and
            unrelated-neighbour contexts; with --freeze-front-end it keeps the base's front end
            and so reads the base's cached query features
  context-gate  with --context-gate: model.train gate on the ricl stage's relative-head checkpoint
            and the base (--base): the context gate (model.gate) trained on the same demos,
            the base's transformer as the fallback where it says the demos do not show the
            prompt's task (checkpoint ricl-NAME-...-gate; the ricl stage's stays as it is)
  calibrate  the serving lambda chosen on priming data the networks never trained on:
            --context-demos clean demos (seed 5) of each --calibration-tasks task, and
            model.train calibrate on the ricl stage's checkpoint over CALIBRATION_LAMBDAS
            (the interpolated chunk's teacher-forced L1 on them; the lowest is written in as
            its serving lambda, with the scores)
  in-context  --unseen tasks (priming tasks of the suite this network never trained on, or
            held-out ones): --context-demos clean demos each (seed 0) uploaded over REST to
            three servers, RICL (the ricl stage's checkpoint), retrieve-and-play (the same
            retrieval encoder and buffer) and the base (no demos: what it does untaught), then
            sim_client.evaluate on all three from the same seeded initial conditions (seed 1)
  finetune  the base and the RICL-VLA each finetuned on every unseen task's context demos
            (model.train finetune, FINETUNE_TRAINING), evaluated on it as the
            in-context stage evaluates (RICL-finetuned retrieving from the same demos), the
            cells added to its results: base-finetuned, ricl-finetuned. --methods picks the
            networks (base, ricl); --finetune-front-end trains their front ends too, even
            after --freeze-front-end (checkpoints *-ft-fe, cells base-finetuned-fe, ...): is a
            frozen front end what keeps a network from an unseen task's objects?
  ablation  RICL with only the first 5 and 10 of those context demos in its buffer, same
            initial conditions, cells added to the in-context results: ricl-5demos, ricl-10demos
  no-loss   RICL on the priming tasks with unrelated demos in each buffer (--context-demos clean
            demos of the next trained task in --tasks, under this task's id and prompt), seed 1:
            does RICL keep the base's success when its context says nothing (the paper's check)?

Layout, under the work folder (experiments.workdir: RICL_WORK_DIR, default data/):
demos/NAME-clean, demos/NAME-noisy (--demos-of OTHER: OTHER's), demos/NAME-miss (NAME's own
unless --continue-from), demos/NAME-unseen (--continue-from OTHER: OTHER's),
checkpoints/base-NAME and ricl-NAME (+ .train/ while training: the stage again resumes),
their finetuned copies checkpoints/base-NAME-ft/TASK and ricl-NAME-ft/TASK,
eval/mastery-NAME, eval/in-context-NAME, logs/.
Each stage skips what is already done.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from client.demos import demo_paths
from client.rest import RestClient
from experiments import figures
from experiments.workdir import (
    CACHE,
    CKPTS,
    DEMOS,
    EVAL,
    PYTHON,
    SERVERS,
    calibrations,
    complete_demo_dir,
    resume_flag,
    run,
    server,
    trained,
)
from retrieval_store.encoder import RETRIEVAL_CAMERA
from sim_client import tasks as task_lib
from sim_client.collect import exit_on_sigterm

ENCODER = "efficientnet-lite0@160"
WRIST_SCENE = "wrist-scene"  # --retrieval-camera: WRIST_SCENE_ENCODER
TOP_WRIST = "top-wrist"  # --retrieval-camera: ENCODER on the wrist and on the top, side by side
NOISE = 0.08
STAGES = ("demos", "train", "evaluate", "ricl", "context-gate", "calibrate", "in-context",
          "finetune", "ablation", "no-loss")  # fmt: skip
HEADS = ("tokens", "chunk")
# RICL priming of the base: the paper's wrong-prompt and unrelated-neighbour contexts
RICL_AUGMENT = ("--wrong-prompt", "0.3", "--unrelated-neighbours", "0.15")
# the relative chunk head alone (a 1M-parameter MLP): bigger batches, a higher rate
RELATIVE_HEAD_TRAINING = ("--batch-size", "256", "--lr", "1e-3", "--warmup", "100")
FINETUNE_TRAINING = ("--epochs", "20", "--lr", "1e-4", "--warmup", "50")
ABLATION_DEMOS = (5, 10)  # and the in-context stage's --context-demos
IN_CONTEXT_METHODS = ("ricl", "retrieve-and-play", "base")
RICL_LAMBDA = 10.0  # the paper's
CHUNK_HEADS = ("hidden", "relative")  # model.model's, written out: the driver imports no torch
EVAL_SEED = 1  # every evaluation's initial conditions unless --eval-seed says otherwise
# initial conditions that neither the training demos (seeds 0, 2, 3) nor the evaluations (1) use
CALIBRATION_SEED = 5
DEMO_SEEDS = frozenset({0, 2, 3, CALIBRATION_SEED})  # clean, noisy, miss, calibration demos
CALIBRATION_LAMBDAS = ("0.25", "0.5", "1", "2", "3", "5", "7", "10", "20")
CALIBRATION_QUERIES = 640


@dataclass(frozen=True)
class DemoSet:
    folder: Path
    count: int
    seed: int
    noise: float
    miss_rate: float = 0.0


def sets(a: argparse.Namespace) -> list[DemoSet]:
    """The clean and the noisy demos (--demos-of's), and the staged-miss ones if asked
    (--continue-from: every set is the earlier attempt's)."""
    source = a.demos_of or a.name
    chosen = [DemoSet(DEMOS / f"{source}-clean", a.demos, 0, 0.0),
              DemoSet(DEMOS / f"{source}-noisy", a.demos, 2, NOISE)]  # fmt: skip
    if a.miss_demos:
        miss = a.continue_from or a.name
        chosen.append(DemoSet(DEMOS / f"{miss}-miss", a.miss_demos, 3, NOISE, miss_rate=1.0))
    return chosen


def checkpoint(name: str, kind: str = "base") -> Path:
    return CKPTS / f"{kind}-{name}"


def ricl_name(a: argparse.Namespace) -> str:
    """NAME for RICL's lambda (10) and retrieval camera (top); NAME-lamL, NAME-wrist,
    NAME-lamL-wrist otherwise, then -res for a residual chunk head, -rel for a relative
    one (-rel-cue when it reads the object cue), -noint without the interpolation layer and
    -uf where its training retrieval left out finished steps: the RICL checkpoint's and the
    evaluations' name."""
    parts = [a.name]
    if a.ricl_lambda != RICL_LAMBDA:
        parts.append(f"lam{a.ricl_lambda:g}")
    if a.retrieval_camera != RETRIEVAL_CAMERA:
        parts.append(a.retrieval_camera)
    if a.ricl_residual:
        parts.append("res")
    if a.ricl_chunk_head == "relative":
        parts.append("rel")
    if a.object_cue:
        parts.append("cue")
    if a.cue_dropout:
        parts.append(f"drop{a.cue_dropout:g}")
    if a.ricl_no_interpolation:
        parts.append("noint")
    if a.ricl_unfinished_index:
        parts.append("uf")
    if a.context_gate:
        parts.append("gate")
        if a.gate_novel_colours:
            parts.append(f"nc{a.gate_novel_colours:g}")
    return "-".join(parts)


def ungated(a: argparse.Namespace) -> argparse.Namespace:
    """The same attempt without --context-gate: what the context-gate stage starts from."""
    return argparse.Namespace(**{**vars(a), "context_gate": False})


def retrieval_encoder(a: argparse.Namespace) -> str:
    """The retrieval encoder's spec: ENCODER on the top camera, or on --retrieval-camera;
    for wrist-scene, ENCODER on the wrist with thumbnails of the fixed cameras; for
    top-wrist, ENCODER on the wrist and on the top camera."""
    if a.retrieval_camera == WRIST_SCENE:
        from model.encoders import WRIST_SCENE_ENCODER  # here: the driver imports no torch

        return WRIST_SCENE_ENCODER
    if a.retrieval_camera == TOP_WRIST:
        return f"{ENCODER}/wrist+{ENCODER}"
    return ENCODER if a.retrieval_camera == RETRIEVAL_CAMERA else f"{ENCODER}/{a.retrieval_camera}"


def stage_demos(a: argparse.Namespace) -> None:
    for demo_set in sets(a):
        for task in a.tasks:
            if complete_demo_dir(demo_set.folder / task, demo_set.count):
                continue
            run([PYTHON, "-m", "sim_client.collect", "--task", task,
                 "--demos", str(demo_set.count), "--seed", str(demo_set.seed),
                 "--noise", str(demo_set.noise), "--miss-rate", str(demo_set.miss_rate),
                 "--home-noise", str(a.home_noise), "--workers", str(a.threads),
                 "--out", str(demo_set.folder)],
                f"collect-{a.name}")  # fmt: skip


def stage_train(a: argparse.Namespace) -> None:
    out = checkpoint(a.name)
    if trained(out):
        return
    folders = [str(demo_set.folder) for demo_set in sets(a)]
    run([PYTHON, "-m", "model.train", "prime", "--base", "--demos", *folders,
         "--encoder", ENCODER, "--cache-dir", str(CACHE), "--out", str(out),
         "--epochs", str(a.epochs), "--lr", "5e-4", "--warmup", "300",
         "--checkpoint-every", "250", "--threads", str(a.threads), *resume_flag(out),
         "--heads", a.heads, "--front-end-steps", str(a.front_end_steps),
         *(["--init-from", str(checkpoint(a.init_from))] if a.init_from else []),
         *(["--freeze-front-end"] if a.freeze_front_end else []),
         *(["--no-shift"] if a.no_shift else []),
         *(["--wrist-relative"] if a.wrist_relative else [])],
        f"train-{a.name}")  # fmt: skip


def stage_evaluate(a: argparse.Namespace) -> None:
    out = EVAL / f"mastery-{a.name}"
    ckpt = checkpoint(a.name)
    if not (ckpt / "config.json").is_file():
        raise SystemExit(f"{ckpt} has no checkpoint yet; run the train stage")
    settings = {"checkpoint": str(ckpt), "policy": "base", "action_head": a.head,
                "data_dir": str(SERVERS / f"mastery-{a.name}")}  # fmt: skip
    with server(f"mastery-{a.name}", **settings) as url:
        with RestClient(url) as rest:
            for task in a.tasks:  # the base needs no demos, only the task
                rest.put_task(task, task_lib.get_task(task).prompt)
        run([PYTHON, "-m", "sim_client.evaluate", "--method", f"base={url}",
             "--tasks", *a.tasks, "--episodes", str(a.episodes), "--seed", str(a.eval_seed),
             "--home-noise", str(a.home_noise), "--trace", "--out", str(out)],
            f"evaluate-mastery-{a.name}")  # fmt: skip
    print((out / "results.md").read_text())


def stage_ricl(a: argparse.Namespace) -> None:
    if a.context_gate:  # the context-gate stage adds the gate to this stage's checkpoint
        stage_ricl(ungated(a))
        return
    source, recipe = _ricl_source(a)
    out = checkpoint(ricl_name(a), "ricl")
    if trained(out):
        return
    folders = [str(demo_set.folder) for demo_set in sets(a)]
    run([PYTHON, "-m", "model.train", "prime", "--demos", *folders, "--init-from", str(source),
         "--encoder", retrieval_encoder(a), "--cache-dir", str(CACHE), "--out", str(out),
         "--epochs", str(a.ricl_epochs), *recipe,
         "--interpolation-lambda", str(a.ricl_lambda),
         *(["--no-interpolation"] if a.ricl_no_interpolation else []),
         *(["--unfinished-index"] if a.ricl_unfinished_index else []),
         "--checkpoint-every", "250", "--threads", str(a.threads),
         *(["--freeze-front-end"] if a.freeze_front_end else []),
         *(["--wrist-relative"] if a.wrist_relative else []), *resume_flag(out)],
        f"train-ricl-{ricl_name(a)}")  # fmt: skip


def stage_context_gate(a: argparse.Namespace) -> None:
    if not a.context_gate:
        raise SystemExit("the context-gate stage makes the --context-gate checkpoint: add "
                         "--context-gate")  # fmt: skip
    source, base = checkpoint(ricl_name(ungated(a)), "ricl"), checkpoint(a.base or a.name)
    out = checkpoint(ricl_name(a), "ricl")
    if trained(out):
        return
    for needed in (source, base):
        if not trained(needed):
            raise SystemExit(f"{needed} is not a finished training run")
    folders = [str(demo_set.folder) for demo_set in sets(a)]
    run([PYTHON, "-m", "model.train", "gate", "--ricl", str(source), "--base", str(base),
         "--demos", *folders, "--out", str(out), "--cache-dir", str(CACHE),
         "--novel-colours", str(a.gate_novel_colours), "--threads", str(a.threads)],
        f"train-gate-{ricl_name(a)}")  # fmt: skip


def _ricl_source(a: argparse.Namespace) -> tuple[Path, list[str]]:
    """The finished checkpoint the ricl stage starts from, and its own training flags.

    RICL primes the base with RICL's contexts. A relative chunk head trains alone onto the
    RICL-VLA of the same recipe (ricl-NAME-..., its transformer and token head kept as they
    are, with the interpolation layer), without wrong-prompt or unrelated-neighbour
    contexts: the head reads no prompt, and it learns to adapt a neighbour, which an
    unrelated one does not show."""
    if a.ricl_chunk_head != "relative":
        base = checkpoint(a.name)
        if not trained(base):
            raise SystemExit(f"{base} is not a finished training run; run the train stage")
        residual = ["--chunk-residual"] if a.ricl_residual else []
        return base, ["--lr", "3e-4", "--warmup", "200", *RICL_AUGMENT, *residual,
                      "--heads", a.heads]  # fmt: skip
    plain = argparse.Namespace(
        **{**vars(a), "ricl_chunk_head": "hidden", "ricl_no_interpolation": False,
           "object_cue": False, "cue_dropout": 0.0, "ricl_unfinished_index": False}
    )  # fmt: skip
    source = CKPTS / a.ricl_source if a.ricl_source else checkpoint(ricl_name(plain), "ricl")
    if not trained(source):
        raise SystemExit(f"{source} is not a finished RICL run; run the ricl stage without "
                         "--ricl-chunk-head first")  # fmt: skip
    cue = ["--object-cue"] if a.object_cue else []
    if a.cue_dropout:
        cue += ["--cue-dropout", str(a.cue_dropout)]
    return source, [*RELATIVE_HEAD_TRAINING, "--chunk-head", "relative", *cue, "--heads", "chunk"]


def calibration_demos(a: argparse.Namespace) -> Path:
    """demos/NAME-calibrate: --context-demos clean demos (CALIBRATION_SEED) of each
    --calibration-tasks task, collected if missing."""
    demos = DEMOS / f"{a.name}-calibrate"
    for task in a.calibration_tasks:
        if not complete_demo_dir(demos / task, a.context_demos):
            run([PYTHON, "-m", "sim_client.collect", "--task", task,
                 "--demos", str(a.context_demos), "--seed", str(CALIBRATION_SEED),
                 "--noise", "0", "--home-noise", str(a.home_noise),
                 "--workers", str(a.threads), "--out", str(demos)],
                f"collect-{a.name}-calibrate")  # fmt: skip
    return demos


def stage_calibrate(a: argparse.Namespace) -> None:
    ricl = checkpoint(ricl_name(a), "ricl")
    if not trained(ricl):
        raise SystemExit(f"{ricl} is not a finished training run; run the ricl stage")
    if not a.calibration_tasks:
        raise SystemExit("the calibrate stage needs --calibration-tasks TASK ... (priming tasks)")
    demos = calibration_demos(a)
    if str(demos) in [record["demos_dir"] for record in calibrations(ricl)]:
        return
    run([PYTHON, "-m", "model.train", "calibrate", str(ricl), "--demos", str(demos),
         "--queries", str(CALIBRATION_QUERIES), "--lambdas", *CALIBRATION_LAMBDAS,
         "--cache-dir", str(CACHE), "--threads", str(a.threads)],
        f"calibrate-{ricl_name(a)}")  # fmt: skip


def networks(a: argparse.Namespace) -> dict[str, Path]:
    """The two networks this recipe compares, by method: the base (--base's, else NAME's)
    and the RICL-VLA."""
    return {"base": checkpoint(a.base or a.name), "ricl": checkpoint(ricl_name(a), "ricl")}


def eval_tag(a: argparse.Namespace) -> str:
    """What tells this evaluation's outputs from the same network's others: -unfin with
    --unfinished-index, -swB with --state-weight B, -ctx-DIR with --context-from DIR, -seedN
    with --eval-seed N."""
    tag = "-unfin" if a.unfinished_index else ""
    tag += f"-sw{a.state_weight:g}" if a.state_weight is not None else ""
    tag += f"-ctx-{Path(a.context_from).name}" if a.context_from else ""
    return tag + (f"-seed{a.eval_seed}" if a.eval_seed != EVAL_SEED else "")


def in_context_servers(a: argparse.Namespace) -> dict[str, dict[str, str]]:
    """Per method, the server's settings: RICL and the base as trained here, and
    retrieve-and-play with the retrieval encoder RICL was trained with."""
    common = {"action_head": a.head}
    retrieval = {"index_finished_steps": "false"} if serves_unfinished(a) else {}
    if a.state_weight is not None:
        retrieval["retrieval_state_weight"] = str(a.state_weight)
    trained_here = networks(a)
    return {
        "ricl": {"checkpoint": str(trained_here["ricl"]), "policy": "ricl", **common, **retrieval},
        "retrieve-and-play": {
            "policy": "retrieve-and-play",
            "encoder": retrieval_encoder(a),
            **retrieval,
        },
        "base": {"checkpoint": str(trained_here["base"]), "policy": "base", **common},
    }


@contextlib.contextmanager
def taught_server(
    name: str, settings: dict[str, str], buffers: dict[str, Path | None], count: int
) -> Iterator[str]:
    """A server on a fresh data dir (SERVERS/NAME) holding each task of ``buffers``, with
    the first ``count`` demos of its folder uploaded over REST (none for None); its URL."""
    data = SERVERS / name
    shutil.rmtree(data, ignore_errors=True)  # every run uploads its buffers afresh
    with server(name, data_dir=str(data), **settings) as url:
        with RestClient(url) as rest:
            for task, folder in buffers.items():
                rest.put_task(task, task_lib.get_task(task).prompt)
                if folder is not None:
                    rest.upload_demos(task, demo_paths(folder)[:count], progress=False)
        yield url


def stage_in_context(a: argparse.Namespace) -> None:
    needed = networks(a)
    for ckpt in (needed[m] for m in a.methods if m in needed):  # retrieve-and-play needs none
        if not trained(ckpt):
            raise SystemExit(f"{ckpt} is not a finished training run")
    demos = unseen_demos(a)
    out = EVAL / f"in-context-{ricl_name(a)}{eval_tag(a)}"
    methods: list[str] = []
    with contextlib.ExitStack() as stack:
        for method in a.methods:
            settings = in_context_servers(a)[method]
            # the base is shown no demos: what the network does untaught
            buffers = {t: None if method == "base" else demos / t for t in a.unseen}
            name = f"in-context-{ricl_name(a)}{eval_tag(a)}-{method}"
            url = stack.enter_context(taught_server(name, settings, buffers, a.context_demos))
            methods += ["--method", f"{method}={url}"]
        # merged: methods evaluated at different times (--methods) share one table
        run([PYTHON, "-m", "sim_client.evaluate", *methods, "--tasks", *a.unseen,
             "--episodes", str(a.episodes), "--seed", str(a.eval_seed),
             "--home-noise", str(a.home_noise), "--trace", "--merge", "--video", a.video,
             "--out", str(out)],
            f"evaluate-in-context-{ricl_name(a)}")  # fmt: skip
    # how far each method leaned on the neighbour: interpolation weights, network vs copy
    diagnostics = figures.diagnostics_table(out, a.methods, a.unseen)
    (out / "diagnostics.md").write_text(diagnostics)
    print((out / "results.md").read_text() + "\n" + diagnostics)


def unseen_demos(a: argparse.Namespace) -> Path:
    """demos/NAME-unseen (--continue-from's), with --context-demos clean demos (seed 0) of
    each --unseen task; or --context-from's folder, which must hold them already."""
    if not a.unseen:
        raise SystemExit("the in-context and finetune stages need --unseen TASK ...")
    if a.context_from:
        folder = Path(a.context_from)
        for task in a.unseen:
            if not complete_demo_dir(folder / task, a.context_demos):
                raise SystemExit(f"{folder / task} lacks {a.context_demos} collected demos")
        return folder
    demos = DEMOS / f"{a.continue_from or a.name}-unseen"
    for task in a.unseen:
        if not complete_demo_dir(demos / task, a.context_demos):
            run([PYTHON, "-m", "sim_client.collect", "--task", task,
                 "--demos", str(a.context_demos), "--seed", "0", "--noise", "0",
                 "--home-noise", str(a.home_noise), "--workers", str(a.threads),
                 "--out", str(demos)], f"collect-{a.name}-unseen")  # fmt: skip
    return demos


def finetuned(a: argparse.Namespace, kind: str, task: str) -> Path:
    """The base's or the RICL-VLA's checkpoint finetuned on ``task``'s context demos (-unfin:
    the RICL-VLA retrieving, while finetuned as when served, without finished steps)."""
    source = networks(a)[kind]
    unfin = "-unfin" if finetunes_unfinished(a, kind) else ""
    return source.with_name(f"{source.name}-ft{front_end_tag(a)}{unfin}") / task


def finetunes_unfinished(a: argparse.Namespace, kind: str) -> bool:
    """Whether ``kind``'s finetuning retrieves without demos' finished steps: the RICL-VLA's
    does where it is served so, since its training retrieval should be its serving one."""
    return kind == "ricl" and serves_unfinished(a)


def serves_unfinished(a: argparse.Namespace) -> bool:
    """Whether RICL and retrieve-and-play are served without demos' finished steps."""
    return a.unfinished_index or a.ricl_unfinished_index


def front_end_tag(a: argparse.Namespace) -> str:
    """-fe in the finetuned checkpoints', cells' and logs' names where the finetuning trains
    the front end too (--finetune-front-end)."""
    return "-fe" if a.finetune_front_end else ""


def stage_finetune(a: argparse.Namespace) -> None:
    """Both networks finetuned on each unseen task's --context-demos demos (the paper's
    RICL-finetuned and base-finetuned), then evaluated on it from the in-context stage's
    initial conditions, into its results (RICL-finetuned retrieves from the same demos)."""
    demos = unseen_demos(a)
    kinds = {kind: source for kind, source in networks(a).items() if kind in a.methods}
    if not kinds:
        raise SystemExit("the finetune stage finetunes the --methods base and ricl: name one")
    frozen = a.freeze_front_end and not a.finetune_front_end
    fe = front_end_tag(a)
    for source in kinds.values():
        if not trained(source):
            raise SystemExit(f"{source} is not a finished training run")
    for task in a.unseen:
        for kind, source in kinds.items():
            out = finetuned(a, kind, task)
            if not trained(out):
                run([PYTHON, "-m", "model.train", "finetune", "--task-demos", str(demos / task),
                     "--from", str(source), "--out", str(out), "--cache-dir", str(CACHE),
                     "--threads", str(a.threads), "--heads", a.heads, *FINETUNE_TRAINING,
                     *(["--freeze-front-end"] if frozen else []),
                     *(["--wrist-relative"] if a.wrist_relative else []),
                     *(["--unfinished-index"] if finetunes_unfinished(a, kind) else []),
                     *resume_flag(out)],
                    f"finetune{fe}-{kind}-{ricl_name(a)}{eval_tag(a)}-{task}")  # fmt: skip
    out = EVAL / f"in-context-{ricl_name(a)}{eval_tag(a)}"
    for task in a.unseen:
        with contextlib.ExitStack() as stack:
            methods: list[str] = []
            for kind in kinds:
                settings = {
                    **in_context_servers(a)[kind],
                    "checkpoint": str(finetuned(a, kind, task)),
                }
                buffers = {task: None if kind == "base" else demos / task}
                name = f"finetuned{fe}-{ricl_name(a)}{eval_tag(a)}-{kind}-{task}"
                url = stack.enter_context(taught_server(name, settings, buffers, a.context_demos))
                methods += ["--method", f"{kind}-finetuned{fe}={url}"]
            run([PYTHON, "-m", "sim_client.evaluate", *methods, "--tasks", task,
                 "--episodes", str(a.episodes), "--seed", str(a.eval_seed),
                 "--home-noise", str(a.home_noise), "--trace", "--merge", "--out", str(out)],
                f"evaluate-finetuned{fe}-{ricl_name(a)}{eval_tag(a)}")  # fmt: skip
    print((out / "results.md").read_text())


def stage_ablation(a: argparse.Namespace) -> None:
    """RICL with only the first 5 and 10 of each unseen task's context demos in its buffer
    (ricl-5demos, ricl-10demos; the in-context stage's RICL is the 20), same initial
    conditions, merged into the in-context stage's results: does success rise with demos?"""
    demos = unseen_demos(a)
    ricl = checkpoint(ricl_name(a), "ricl")
    if not trained(ricl):
        raise SystemExit(f"{ricl} is not a finished training run")
    settings = in_context_servers(a)["ricl"]
    with contextlib.ExitStack() as stack:
        methods: list[str] = []
        for count in ABLATION_DEMOS:
            name = f"ablation-{ricl_name(a)}{eval_tag(a)}-{count}demos"
            buffers = {task: demos / task for task in a.unseen}
            url = stack.enter_context(taught_server(name, settings, buffers, count))
            methods += ["--method", f"ricl-{count}demos={url}"]
        out = EVAL / f"in-context-{ricl_name(a)}{eval_tag(a)}"
        run([PYTHON, "-m", "sim_client.evaluate", *methods, "--tasks", *a.unseen,
             "--episodes", str(a.episodes), "--seed", str(a.eval_seed),
             "--home-noise", str(a.home_noise), "--trace", "--merge", "--out", str(out)],
            f"evaluate-ablation-{ricl_name(a)}")  # fmt: skip
    print((out / "results.md").read_text())


def unrelated_buffers(tasks: list[str]) -> dict[str, str]:
    """Each trained task's buffer comes from the next one's demos (cyclic): unrelated."""
    return {task: tasks[(i + 1) % len(tasks)] for i, task in enumerate(tasks)}


def stage_no_loss(a: argparse.Namespace) -> None:
    ricl = checkpoint(ricl_name(a), "ricl")
    if len(a.tasks) < 2 or not trained(ricl):
        raise SystemExit(f"the no-loss stage needs >= 2 --tasks and a finished {ricl}")
    out = EVAL / f"no-loss-{ricl_name(a)}{eval_tag(a)}"
    clean = sets(a)[0].folder
    buffers = {task: clean / other for task, other in unrelated_buffers(a.tasks).items()}
    settings = in_context_servers(a)["ricl"]
    name = f"no-loss-{ricl_name(a)}{eval_tag(a)}"
    with taught_server(name, settings, buffers, a.context_demos) as url:
        run([PYTHON, "-m", "sim_client.evaluate", "--method", f"ricl-unrelated={url}",
             "--tasks", *a.tasks, "--episodes", str(a.episodes), "--seed", str(a.eval_seed),
             "--home-noise", str(a.home_noise), "--trace", "--out", str(out)],
            f"evaluate-no-loss-{ricl_name(a)}")  # fmt: skip
    print((out / "results.md").read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--name", required=True, help="this attempt's name")
    p.add_argument("--demos-of", help="use the demos of this earlier attempt (default: NAME's)")
    p.add_argument("--init-from", metavar="OTHER",
                   help="start from this attempt's checkpoint")  # fmt: skip
    p.add_argument("--continue-from", metavar="OTHER",
                   help="train OTHER's finished base on for --epochs more, on OTHER's demos "
                        "(every set), its front end kept: --demos-of, --init-from OTHER, "
                        "--front-end-steps 0")  # fmt: skip
    p.add_argument("--base", metavar="OTHER",
                   help="the base the in-context and finetune stages compare with: "
                        "checkpoints/base-OTHER instead of base-NAME (for a RICL head "
                        "trained onto another recipe's network, --ricl-source)")  # fmt: skip
    p.add_argument("--tasks", nargs="+", required=True, help="priming tasks")
    p.add_argument("--demos", type=int, default=60, help="per task and set (clean, noisy)")
    p.add_argument("--miss-demos", type=int, default=0,
                   help="per task: noisy demos that begin with a staged missed grasp")  # fmt: skip
    p.add_argument("--home-noise", type=float, default=0.3)
    p.add_argument("--epochs", type=float, default=8.0)
    p.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--heads", choices=("both", *HEADS), default="both", help="heads trained")
    p.add_argument("--head", choices=HEADS, default="chunk", help="served head")
    p.add_argument("--front-end-steps", type=int, default=0,
                   help="train the front end alone to locate the scene items first")  # fmt: skip
    p.add_argument("--no-shift", action="store_true",
                   help="no random-shift augmentation (cameras are fixed)")  # fmt: skip
    p.add_argument("--wrist-relative", action="store_true",
                   help="the wrist camera locates items relative to the hand")  # fmt: skip
    p.add_argument("--freeze-front-end", action="store_true",
                   help="then keep it fixed: the policy trains on its cached features")  # fmt: skip
    p.add_argument("--finetune-front-end", action="store_true",
                   help="finetune stage: train the front end too "
                        "(checkpoints *-ft-fe, cells *-finetuned-fe)")  # fmt: skip
    p.add_argument("--ricl-epochs", type=float, default=3.0, help="of the ricl stage")
    p.add_argument("--ricl-lambda", type=float, default=RICL_LAMBDA,
                   help="the interpolation layer's lambda, trained and served (not 10: "
                        "checkpoint ricl-NAME-lamL, evaluations *-NAME-lamL)")  # fmt: skip
    p.add_argument("--ricl-residual", action="store_true",
                   help="the ricl stage's chunk head regresses a correction to the "
                        "nearest neighbour's chunk, from zero (ricl-NAME-...-res)")  # fmt: skip
    p.add_argument("--ricl-chunk-head", choices=CHUNK_HEADS, default="hidden",
                   help="relative: the ricl stage trains a relative chunk head alone onto "
                        "the same recipe's RICL-VLA (ricl-NAME-...-rel)")  # fmt: skip
    p.add_argument("--ricl-source", default=None,
                   help="with --ricl-chunk-head relative: the finished RICL-VLA (a folder in "
                        "checkpoints/) the head trains onto, instead of the same recipe's; "
                        "its transformer and front end are kept, so its retrieval need not "
                        "be this one's")  # fmt: skip
    p.add_argument("--object-cue", action="store_true",
                   help="with --ricl-chunk-head relative: the head also reads where each "
                        "neighbour's grasped object is in the query's frames (model.cue; "
                        "ricl-NAME-...-rel-cue)")  # fmt: skip
    p.add_argument("--cue-dropout", type=float, default=0.0,
                   help="with --object-cue: the chance per training context that its "
                        "neighbours' cues read absent, as for a demo that grasps nothing "
                        "(ricl-NAME-...-cue-dropP)")  # fmt: skip
    p.add_argument("--context-gate", action="store_true",
                   help="the RICL-VLA with a context gate over the base (model.gate), made by "
                        "the context-gate stage (ricl-NAME-...-gate)")  # fmt: skip
    p.add_argument("--gate-novel-colours", type=float, default=0.0, metavar="P",
                   help="context-gate stage: a share P of its novel-prompt contexts show a "
                        "random grasp colour (ricl-NAME-...-gate-ncP)")  # fmt: skip
    p.add_argument("--ricl-no-interpolation", action="store_true",
                   help="the ricl stage trains and serves without the interpolation layer: "
                        "the network's chunk is served as it is (ricl-NAME-...-noint)")  # fmt: skip
    p.add_argument("--retrieval", "--retrieval-camera", dest="retrieval_camera",
                   choices=("top", "wrist", WRIST_SCENE, TOP_WRIST),
                   default=RETRIEVAL_CAMERA,
                   help="what RICL and retrieve-and-play retrieve by (--retrieval-camera, "
                        "its older name, still works): a camera (RICL's: top; another: "
                        "ricl-NAME-CAMERA and evaluations *-NAME-CAMERA) or a composite; "
                        "wrist-scene: the wrist's features with thumbnails of the fixed "
                        "cameras (model.encoders.WRIST_SCENE_ENCODER); top-wrist: the "
                        "wrist's and the top's features side by side")  # fmt: skip
    p.add_argument("--calibration-tasks", nargs="+", default=[],
                   help="calibrate stage: priming tasks whose fresh demos pick lambda")  # fmt: skip
    p.add_argument("--unseen", nargs="+", default=[],
                   help="in-context stage: tasks the network never trained on")  # fmt: skip
    p.add_argument("--context-from", metavar="DIR",
                   help="in-context stage: the uploaded demos come from DIR/TASK (collected "
                        "already), not demos/NAME-unseen (evaluations *-ctx-DIR)")  # fmt: skip
    p.add_argument("--state-weight", type=float, metavar="B",
                   help="RICL and retrieve-and-play retrieve ranking by image distance + B x "
                        "the arm's joint distance (RICL_RETRIEVAL_STATE_WEIGHT; default: the "
                        "checkpoint's; evaluations *-swB)")  # fmt: skip
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED,
                   help=f"seed of every evaluation's initial conditions (default {EVAL_SEED}); "
                        "another gives a fresh set, e.g. to confirm a result chosen on seed 1 "
                        "(evaluations *-seedN)")  # fmt: skip
    p.add_argument("--unfinished-index", action="store_true",
                   help="RICL and retrieve-and-play retrieve only the steps before each "
                        "demo's last release (RICL_INDEX_FINISHED_STEPS=false; "
                        "evaluations *-unfin)")  # fmt: skip
    p.add_argument("--ricl-unfinished-index", action="store_true",
                   help="the ricl stage's training retrieval leaves out each demo's steps "
                        "after its last release, and RICL and retrieve-and-play are served "
                        "so (ricl-NAME-...-uf)")  # fmt: skip
    p.add_argument("--context-demos", type=int, default=20,
                   help="in-context stage: demos uploaded per unseen task")  # fmt: skip
    p.add_argument("--methods", nargs="+", choices=IN_CONTEXT_METHODS,
                   default=list(IN_CONTEXT_METHODS),
                   help="in-context stage: the methods evaluated; finetune stage: the "
                        "networks finetuned (base, ricl)")  # fmt: skip
    p.add_argument("--video", choices=("none", "gif"), default="none",
                   help="in-context stage: each episode's video too (for gifs)")  # fmt: skip
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES[:3]))
    a = p.parse_args(argv)
    if a.eval_seed in DEMO_SEEDS:
        raise SystemExit(f"--eval-seed {a.eval_seed} is a demo seed ({sorted(DEMO_SEEDS)}): "
                         "its initial conditions are the demos' own; pick another")  # fmt: skip
    if a.continue_from:
        if a.front_end_steps:
            raise SystemExit("--continue-from keeps OTHER's front end: drop --front-end-steps")
        a.demos_of = a.init_from = a.continue_from
    for task in a.tasks:
        if task_lib.get_task(task).split != task_lib.PRIMING:
            raise SystemExit(f"{task} is not a priming task; the gate is about priming tasks")
    if outside := sorted(set(a.calibration_tasks) - set(a.tasks)):
        raise SystemExit(f"{outside}: not among --tasks; lambda is chosen on priming tasks")
    if overlap := sorted(set(a.unseen) & set(a.tasks)):
        raise SystemExit(f"{overlap}: trained on, so not unseen; pick tasks outside --tasks")
    if a.object_cue and a.ricl_chunk_head != "relative":
        raise SystemExit("--object-cue is read by the relative chunk head: add "
                         "--ricl-chunk-head relative")  # fmt: skip
    if a.cue_dropout and not a.object_cue:
        raise SystemExit("--cue-dropout hides the object cue: add --object-cue")
    if a.context_gate and not a.object_cue:
        raise SystemExit("--context-gate reads the neighbours' grasp colours: add --object-cue "
                         "(and --ricl-chunk-head relative)")  # fmt: skip
    if a.ricl_source and a.ricl_chunk_head != "relative":
        raise SystemExit("--ricl-source names what a relative head trains onto: add "
                         "--ricl-chunk-head relative, or drop --ricl-source")  # fmt: skip
    os.environ.setdefault("MUJOCO_GL", "egl")
    runners = {"demos": stage_demos, "train": stage_train, "evaluate": stage_evaluate,
               "ricl": stage_ricl, "context-gate": stage_context_gate, "calibrate": stage_calibrate,
               "in-context": stage_in_context,
               "finetune": stage_finetune, "ablation": stage_ablation,
               "no-loss": stage_no_loss}  # fmt: skip
    for stage in a.stages:
        runners[stage](a)
    return 0


if __name__ == "__main__":
    exit_on_sigterm()  # its servers and commands stop with it
    raise SystemExit(main())
