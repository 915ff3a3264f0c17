"""The experiment driver's bookkeeping and the results figures (no training, no servers)."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import ClassVar

import imageio.v3 as iio
import numpy as np
import pytest

from experiments import figures, reproduce, workdir
from model.encoders import WRIST_SCENE_ENCODER


def cell(episodes: int, successes: int, **waypoints: int) -> dict:
    return {"episodes": episodes, "successes": successes, "waypoints": waypoints}


def test_reproduce_runs_masterys_recipe_on_the_whole_suite_stage_by_stage(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[list[str]] = []
    monkeypatch.setattr(reproduce.mastery, "main", lambda argv: calls.append(argv) or 0)
    monkeypatch.setattr(reproduce, "stage_keep", lambda: calls.append(["--stages", "keep"]))
    stages = list(reproduce.MASTERY_STAGES)
    assert reproduce.main(["--stages", *stages]) == 0
    # each network is kept the moment it is trained
    assert [c[c.index("--stages") + 1] for c in calls] == [
        "demos", "train", "keep", "train", "keep", "evaluate", "ricl", "keep", "calibrate",
        "keep", "demos", "ricl", "keep", "context-gate", "in-context", "finetune", "ablation",
        "no-loss",
    ]  # fmt: skip
    calls = [c for c in calls if c[-1] != "keep"]
    names = [c[c.index("--name") + 1] for c in calls]
    # the first pass, then the base trained on, then the served head trained onto its RICL-VLA
    assert names == ["s", "s", *["t"] * 4, *[reproduce.CUE_NAME] * 7]
    for argv in calls[2:6]:  # on the first pass's demos and weights, its front end kept
        assert argv[argv.index("--continue-from") + 1] == "s"
        assert "--front-end-steps" not in argv
    for argv in calls[6:]:  # the cue head: onto v3t's RICL-VLA, compared with v3t's base
        assert argv[argv.index("--ricl-source") + 1] == "ricl-t-lam1-wrist"
        assert argv[argv.index("--base") + 1] == "t"
        assert "--object-cue" in argv and "--ricl-no-interpolation" in argv
        assert argv[argv.index("--ricl-chunk-head") + 1] == "relative"
        assert "--context-gate" in argv  # served gated over the base; the ricl stage trains
    assert calls[1][calls[1].index("--front-end-steps") + 1] == "2000"
    for argv in calls:
        tasks = argv[argv.index("--tasks") + 1 : argv.index("--unseen")]
        unseen = argv[argv.index("--unseen") + 1 :][: len(reproduce.held_out())]
        assert sorted(tasks) == sorted(reproduce.priming())  # every priming task
        assert sorted(unseen) == sorted(reproduce.held_out())  # every held-out one, unseen
    episodes = {c[c.index("--stages") + 1]: c[c.index("--episodes") + 1]
                for c in calls if "--episodes" in c}  # fmt: skip
    assert episodes == {"evaluate": "10", "in-context": "20", "finetune": "20",
                        "ablation": "20", "no-loss": "10"}  # fmt: skip
    (in_context,) = [c for c in calls if c[c.index("--stages") + 1] == "in-context"]
    assert in_context[in_context.index("--video") + 1] == "gif"  # the figures' rollouts
    assert set(reproduce.CALIBRATION_TASKS) <= set(reproduce.priming())  # lambda: priming data


def test_reproduce_reads_masterys_layout_for_its_figures_and_ships_its_ricl_run() -> None:
    from experiments import mastery

    assert reproduce.transformer_checkpoint() == mastery.CKPTS / "ricl-t-lam1-wrist"
    name = reproduce.ricl_name(cue=True)
    assert name == f"r-lam1-wrist-rel-cue-noint-gate-nc{reproduce.GATE_NOVEL_COLOURS:g}"
    assert reproduce.ricl_checkpoint() == mastery.CKPTS / f"ricl-{name}"
    # the cue head the gate is added to, which the cue stage trains and keep keeps
    assert reproduce.cue_checkpoint() == mastery.CKPTS / "ricl-r-lam1-wrist-rel-cue-noint"
    dirs = reproduce.results_dirs()
    assert dirs["main"] == mastery.EVAL / f"in-context-{name}-unfin"  # served without finished
    assert dirs["no-loss"] == mastery.EVAL / f"no-loss-{name}-unfin"  # steps in its index
    assert dirs["gate"] == mastery.EVAL / "mastery-t"


def test_ship_refuses_an_unfinished_ricl_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(reproduce, "trained", lambda ckpt: False)
    monkeypatch.setattr(reproduce, "restore_gate", lambda: None)
    with pytest.raises(SystemExit, match="not a finished training run"):
        reproduce.main(["--stages", "ship"])


def test_ship_serves_the_cue_head_without_finished_steps_in_its_index(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    commands: list[list[str]] = []
    monkeypatch.setattr(reproduce, "trained", lambda ckpt: True)
    monkeypatch.setattr(reproduce, "SHIPPED", tmp_path / "ricl-default")
    monkeypatch.setattr(reproduce, "copy_checkpoint", lambda source, target: target.mkdir())
    monkeypatch.setattr(reproduce, "run", lambda args, log: commands.append(args))
    reproduce.stage_ship()
    (serve,) = commands
    assert serve[serve.index("--head") + 1] == "chunk"
    assert serve[serve.index("--index-finished") + 1] == "no"
    assert (tmp_path / "ricl-default").is_dir()


def test_a_run_stopped_after_its_front_end_stage_is_resumed_not_restarted(
    tmp_path: Path,
) -> None:
    out = tmp_path / "base-x"
    assert workdir.resume_flag(out) == []  # nothing yet: a fresh run
    out.mkdir()
    (out / "config.json").write_text("{}")  # saved once the front end was trained
    assert workdir.resume_flag(out) == ["--resume"]
    (out / "config.json").unlink()
    (tmp_path / "base-x.train").mkdir()  # optimiser state of a periodic checkpoint
    assert workdir.resume_flag(out) == ["--resume"]


def test_rates_pool_episodes_and_average_waypoints() -> None:
    cells = {"a": cell(10, 2, reach=10, grasp=4), "b": cell(10, 0, reach=5, grasp=0)}
    success, waypoints, episodes = figures.rates(cells)
    assert success == pytest.approx(0.1)
    assert waypoints == pytest.approx(np.mean([0.7, 0.25]))
    assert episodes == 20


def test_the_ablation_adds_the_main_run_as_20_demos() -> None:
    main = {"ricl": {"t": cell(10, 6)}}
    ablation = {"ricl-10demos": {"t": cell(10, 4)}, "ricl-5demos": {"t": cell(10, 1)}}
    methods = figures.ablation_methods(main, ablation)
    assert list(methods) == ["ricl-5demos", "ricl-10demos", "ricl-20demos"]
    assert [c["t"]["successes"] for c in methods.values()] == [1, 4, 6]


def test_side_by_side_stacks_two_rollouts_and_holds_the_shorter(tmp_path: Path) -> None:
    # frames differ (GIF writers merge identical consecutive frames)
    short = np.stack([np.full((16, 24, 3), 10 * i, np.uint8) for i in range(4)])
    long = np.stack([np.full((16, 24, 3), 160 + 10 * i, np.uint8) for i in range(8)])
    iio.imwrite(tmp_path / "a.gif", short, duration=60, loop=0)
    iio.imwrite(tmp_path / "b.gif", long, duration=60, loop=0)
    figures.side_by_side(tmp_path / "a.gif", tmp_path / "b.gif", ("A", "B"), tmp_path / "ab.gif")
    frames = iio.imread(tmp_path / "ab.gif", index=None)
    assert frames.shape[:3] == (3, 16, 12)  # every 3rd of 8 frames, half of (16+16, 24)
    assert frames[..., 8:, :, :3].mean() > 150  # bottom half: the second rollout


def test_gifs_show_rolls_where_ricl_did_best_and_base_did_not(tmp_path: Path) -> None:
    results = {"ricl": {"a": cell(10, 0, x=3), "b": cell(10, 2, x=5), "c": cell(10, 0, x=9)}}
    assert figures.gif_tasks(results, count=2) == ["b", "c"]
    outcomes = {
        "ricl": [(False, 1), (True, 2), (True, 3)],
        "base": [(False, 0), (True, 4), (False, 0)],
    }
    for method, episodes in outcomes.items():
        folder = tmp_path / "episodes" / method / "t"
        folder.mkdir(parents=True)
        for i, (success, reached) in enumerate(episodes):
            record = {"success": success, "waypoints": {f"w{k}": k < reached for k in range(4)}}
            (folder / f"episode_{i:04d}.json").write_text(json.dumps(record))
    assert figures.pick_episode(tmp_path, "t") == 2  # RICL succeeded where base failed


def test_mastery_collects_wide_start_demos_and_trains_the_base_on_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from experiments import mastery

    commands: list[list[str]] = []
    monkeypatch.setattr(mastery, "run", lambda args, log: commands.append(args))
    monkeypatch.setattr(mastery, "DEMOS", tmp_path / "demos")
    monkeypatch.setattr(mastery, "CKPTS", tmp_path / "checkpoints")
    task = reproduce.priming()[0]
    done = tmp_path / "demos" / "x-clean" / task
    done.mkdir(parents=True)
    for i in range(6):
        (done / f"demo_{i:04d}.npz").write_bytes(b"")
    assert mastery.main(["--name", "x", "--tasks", task, "--demos", "6", "--home-noise", "0.25",
                         "--stages", "demos", "train"]) == 0  # fmt: skip
    collect, train = commands  # the clean set is collected already, only the noisy one runs
    assert collect[collect.index("--out") + 1] == str(tmp_path / "demos" / "x-noisy")
    assert collect[collect.index("--home-noise") + 1] == "0.25"
    assert collect[collect.index("--noise") + 1] == str(mastery.NOISE)
    assert "--base" in train and "--resume" not in train
    assert train[train.index("--out") + 1] == str(tmp_path / "checkpoints" / "base-x")
    (tmp_path / "checkpoints" / "base-x.train").mkdir(parents=True)
    commands.clear()
    mastery.main(["--name", "x", "--tasks", task, "--stages", "train", "--front-end-steps", "9",
                  "--freeze-front-end", "--no-shift"])  # fmt: skip
    assert "--resume" in commands[0] and "--freeze-front-end" in commands[0]
    assert "--no-shift" in commands[0]
    assert commands[0][commands[0].index("--front-end-steps") + 1] == "9"
    commands.clear()
    mastery.main(["--name", "y", "--demos-of", "x", "--tasks", task, "--stages", "train"])
    assert str(tmp_path / "demos" / "x-clean") in commands[0]  # x's demos, y's checkpoint
    assert commands[0][commands[0].index("--out") + 1] == str(tmp_path / "checkpoints" / "base-y")
    commands.clear()
    noisy = tmp_path / "demos" / "x-noisy" / task
    noisy.mkdir(parents=True)
    for i in range(6):
        (noisy / f"demo_{i:04d}.npz").write_bytes(b"")
    mastery.main(["--name", "z", "--demos-of", "x", "--demos", "6", "--miss-demos", "4",
                  "--init-from", "x", "--tasks", task, "--stages", "demos", "train"])  # fmt: skip
    collect, train = commands  # x's sets are there; z's staged-miss set is collected
    assert collect[collect.index("--out") + 1] == str(tmp_path / "demos" / "z-miss")
    assert collect[collect.index("--miss-rate") + 1] == "1.0"
    assert collect[collect.index("--demos") + 1] == "4"
    assert (
        str(tmp_path / "demos" / "z-miss") in train and str(tmp_path / "demos" / "x-noisy") in train
    )
    assert train[train.index("--init-from") + 1] == str(tmp_path / "checkpoints" / "base-x")
    commands.clear()
    mastery.main(["--name", "c", "--continue-from", "x", "--demos", "6", "--miss-demos", "4",
                  "--tasks", task, "--stages", "train"])  # fmt: skip
    train = commands[0]  # every set x's, x's weights, no front-end stage of its own
    for demo_set in ("x-clean", "x-noisy", "x-miss"):
        assert str(tmp_path / "demos" / demo_set) in train
    assert train[train.index("--init-from") + 1] == str(tmp_path / "checkpoints" / "base-x")
    assert train[train.index("--front-end-steps") + 1] == "0"
    assert train[train.index("--out") + 1] == str(tmp_path / "checkpoints" / "base-c")
    with pytest.raises(SystemExit, match="keeps OTHER's front end"):
        mastery.main(["--name", "c", "--continue-from", "x", "--front-end-steps", "100",
                      "--tasks", task])  # fmt: skip
    with pytest.raises(SystemExit, match="not a priming task"):
        mastery.main(["--name", "x", "--tasks", reproduce.held_out()[0]])


def mastery_without_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, finished: set[str]
) -> tuple[ModuleType, list[list[str]]]:
    """experiments.mastery with its folders under tmp_path, the commands it would run
    recorded (not run), and a checkpoint trained when its folder's name is in ``finished``."""
    from experiments import mastery

    commands: list[list[str]] = []
    monkeypatch.setattr(mastery, "run", lambda args, log: commands.append(args))
    for name in ("DEMOS", "CKPTS", "SERVERS", "EVAL"):
        monkeypatch.setattr(mastery, name, tmp_path / name.lower())
    monkeypatch.setattr(mastery, "trained", lambda ckpt: ckpt.name in finished)
    return mastery, commands


def fake_servers(mastery: ModuleType, monkeypatch: pytest.MonkeyPatch) -> dict[str, dict]:
    """mastery's servers started in name only (their settings recorded by name, the URL
    http://NAME) and taught through RecordingRest; the record of settings."""
    started: dict[str, dict] = {}

    @contextlib.contextmanager
    def fake_server(name: str, **settings: str) -> Iterator[str]:
        started[name] = settings
        yield f"http://{name}"

    monkeypatch.setattr(mastery, "server", fake_server)
    monkeypatch.setattr(RecordingRest, "uploads", {})
    monkeypatch.setattr(mastery, "RestClient", RecordingRest)
    return started


def collected(folder: Path, tasks: list[str], demos: int) -> None:
    """As if ``demos`` demos of each task had been collected into folder/<task>/."""
    for task in tasks:
        (folder / task).mkdir(parents=True)
        for i in range(demos):
            (folder / task / f"demo_{i:04d}.npz").write_bytes(b"")


def evaluated(out: Path) -> None:
    """As if sim_client.evaluate had written its table into ``out``."""
    out.mkdir(parents=True)
    (out / "results.md").write_text("table")


class RecordingRest:
    """mastery's RestClient, recording each server's uploads: (task, demo folder, count)."""

    uploads: ClassVar[dict[str, list[tuple[str, str, int]]]] = {}

    def __init__(self, url: str) -> None:
        self.url = url

    def __enter__(self) -> RecordingRest:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def put_task(self, task: str, prompt: str) -> None:
        self.uploads.setdefault(self.url, [])

    def upload_demos(self, task: str, paths: list, progress: bool = True) -> None:
        self.uploads[self.url].append((task, Path(paths[0]).parent.name, len(paths)))


def test_mastery_primes_ricl_on_the_base_and_teaches_it_unseen_tasks_over_rest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished: set[str] = set()
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    trained_on, unseen = reproduce.priming()[:2], reproduce.priming()[2:4]
    args = ["--name", "x", "--tasks", *trained_on, "--demos", "6", "--freeze-front-end"]
    with pytest.raises(SystemExit, match="not a finished training run"):
        mastery.main([*args, "--stages", "ricl"])  # no base yet
    finished.add("base-x")
    mastery.main([*args, "--stages", "ricl", "--ricl-epochs", "2"])
    (prime,) = commands
    commands.clear()
    assert "--base" not in prime and "--freeze-front-end" in prime
    assert prime[prime.index("--init-from") + 1] == str(tmp_path / "ckpts" / "base-x")
    assert prime[prime.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x")
    assert prime[prime.index("--epochs") + 1] == "2.0"
    assert "--wrong-prompt" in prime and "--unrelated-neighbours" in prime
    assert str(tmp_path / "demos" / "x-clean") in prime  # the base's own demos
    assert prime[prime.index("--interpolation-lambda") + 1] == str(mastery.RICL_LAMBDA)
    commands.clear()
    mastery.main([*args, "--stages", "ricl", "--ricl-lambda", "1"])
    assert commands[0][commands[0].index("--interpolation-lambda") + 1] == "1.0"
    assert commands[0][commands[0].index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    assert "--chunk-residual" not in commands[0]
    commands.clear()
    mastery.main([*args, "--stages", "ricl", "--ricl-lambda", "1", "--ricl-residual"])
    assert "--chunk-residual" in commands[0]
    out = commands[0][commands[0].index("--out") + 1]
    assert out == str(tmp_path / "ckpts" / "ricl-x-lam1-res")  # beside the plain run, not over it
    commands.clear()
    relative = [*args, "--stages", "ricl", "--ricl-lambda", "1", "--ricl-chunk-head", "relative"]
    with pytest.raises(SystemExit, match="not a finished RICL run"):
        mastery.main(relative)  # it trains onto the plain run, which is not finished
    finished.add("ricl-x-lam1")
    mastery.main(relative)
    (head,) = commands
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    assert head[head.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1-rel")
    assert head[head.index("--chunk-head") + 1] == "relative"
    assert head[head.index("--heads") + 1] == "chunk"  # the head alone
    assert "--wrong-prompt" not in head and "--unrelated-neighbours" not in head
    assert "--no-interpolation" not in head
    commands.clear()
    mastery.main([*relative, "--ricl-no-interpolation"])  # still onto the plain run, with its layer
    (head,) = commands
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    assert head[head.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1-rel-noint")
    assert "--no-interpolation" in head
    assert "--object-cue" not in head
    commands.clear()
    mastery.main([*relative, "--ricl-no-interpolation", "--object-cue"])  # the cue: its own run
    (head,) = commands
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    assert head[head.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1-rel-cue-noint")
    assert "--object-cue" in head and head[head.index("--chunk-head") + 1] == "relative"
    assert "--cue-dropout" not in head
    commands.clear()
    mastery.main([*relative, "--ricl-no-interpolation", "--object-cue", "--cue-dropout", "0.2"])
    (head,) = commands  # its own run, still onto the plain one
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    out = head[head.index("--out") + 1]
    assert out == str(tmp_path / "ckpts" / "ricl-x-lam1-rel-cue-drop0.2-noint")
    assert head[head.index("--cue-dropout") + 1] == "0.2"
    commands.clear()
    with pytest.raises(SystemExit, match="--object-cue"):
        mastery.main([*relative, "--cue-dropout", "0.2"])
    mastery.main([*relative, "--ricl-no-interpolation", "--ricl-unfinished-index"])
    (head,) = commands  # training retrieval without finished steps: its own run
    assert "--unfinished-index" in head
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1")
    assert head[head.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1-rel-noint-uf")
    commands.clear()
    with pytest.raises(SystemExit, match="--ricl-chunk-head relative"):  # read by that head only
        mastery.main([*args, "--stages", "ricl", "--object-cue"])
    finished.add("elsewhere")  # --ricl-source: onto another finished RICL-VLA, by its folder
    scene = ["--retrieval-camera", "wrist-scene", "--ricl-source", "elsewhere"]
    mastery.main([*relative, *scene])
    (head,) = commands
    assert head[head.index("--init-from") + 1] == str(tmp_path / "ckpts" / "elsewhere")
    assert head[head.index("--out") + 1] == str(tmp_path / "ckpts" / "ricl-x-lam1-wrist-scene-rel")
    assert head[head.index("--encoder") + 1] == WRIST_SCENE_ENCODER
    commands.clear()
    for option in ("--retrieval-camera", "--retrieval"):  # the older name and the newer
        mastery.main([*relative, option, "top-wrist", "--ricl-source", "elsewhere"])
        (head,) = commands
        assert head[head.index("--encoder") + 1] == f"{mastery.ENCODER}/wrist+{mastery.ENCODER}"
        assert head[head.index("--out") + 1].endswith("ricl-x-lam1-top-wrist-rel")
        commands.clear()
    with pytest.raises(SystemExit, match="--ricl-chunk-head relative"):  # not silently ignored
        mastery.main([*args, "--stages", "ricl", "--ricl-source", "elsewhere"])
    assert commands == []
    with pytest.raises(SystemExit, match="not unseen"):
        mastery.main([*args, "--stages", "in-context", "--unseen", trained_on[0]])

    finished.add("ricl-x")
    commands.clear()
    started = fake_servers(mastery, monkeypatch)
    uploads = RecordingRest.uploads
    collected(tmp_path / "demos" / "x-unseen", unseen, 5)  # no collection runs for these
    evaluated(tmp_path / "eval" / "in-context-x")
    mastery.main([*args, "--stages", "in-context", "--unseen", *unseen, "--context-demos", "4"])
    (evaluate,) = commands
    methods = [evaluate[i + 1] for i, a in enumerate(evaluate) if a == "--method"]
    assert [m.split("=")[0] for m in methods] == list(mastery.IN_CONTEXT_METHODS)
    assert evaluate[evaluate.index("--tasks") + 1 : evaluate.index("--tasks") + 3] == unseen
    assert evaluate[evaluate.index("--seed") + 1] == "1"
    assert "--merge" in evaluate  # a later run of one method keeps the others' cells
    settings = started
    assert settings["in-context-x-ricl"]["checkpoint"] == str(tmp_path / "ckpts" / "ricl-x")
    assert settings["in-context-x-retrieve-and-play"]["encoder"] == mastery.ENCODER
    assert settings["in-context-x-base"]["policy"] == "base"
    assert uploads["http://in-context-x-ricl"] == [(t, t, 4) for t in unseen]
    assert uploads["http://in-context-x-retrieve-and-play"] == [(t, t, 4) for t in unseen]
    assert uploads["http://in-context-x-base"] == []  # the base is shown no demos
    diagnostics = (tmp_path / "eval" / "in-context-x" / "diagnostics.md").read_text()
    assert "interpolation weight" in diagnostics

    finished.add("ricl-x-lam1")  # another lambda: its own checkpoint, servers and results
    commands.clear()
    started.clear()
    (tmp_path / "eval" / "in-context-x-lam1").mkdir(parents=True)
    (tmp_path / "eval" / "in-context-x-lam1" / "results.md").write_text("table")
    mastery.main([*args, "--stages", "in-context", "--unseen", *unseen, "--context-demos", "4",
                  "--ricl-lambda", "1", "--methods", "ricl"])  # fmt: skip
    (evaluate,) = commands
    assert [evaluate[i + 1] for i, a in enumerate(evaluate) if a == "--method"] == [
        "ricl=http://in-context-x-lam1-ricl"
    ]
    assert evaluate[evaluate.index("--out") + 1] == str(tmp_path / "eval" / "in-context-x-lam1")
    assert started["in-context-x-lam1-ricl"]["checkpoint"] == str(
        tmp_path / "ckpts" / "ricl-x-lam1"
    )
    commands.clear()  # --base: compared with another recipe's base, not base-NAME
    started.clear()
    with pytest.raises(SystemExit, match="base-other is not a finished"):
        mastery.main([*args, "--stages", "in-context", "--unseen", *unseen, "--base", "other"])
    finished.add("base-other")
    mastery.main([*args, "--stages", "in-context", "--unseen", *unseen, "--ricl-lambda", "1",
                  "--methods", "base", "ricl", "--base", "other"])  # fmt: skip
    base = started["in-context-x-lam1-base"]["checkpoint"]
    assert base == str(tmp_path / "ckpts" / "base-other")
    assert started["in-context-x-lam1-ricl"]["checkpoint"] == str(
        tmp_path / "ckpts" / "ricl-x-lam1"
    )

    commands.clear()  # retrieval by the wrist camera: the same, for both methods that retrieve
    started.clear()
    (tmp_path / "eval" / "in-context-x-wrist").mkdir(parents=True)
    (tmp_path / "eval" / "in-context-x-wrist" / "results.md").write_text("table")
    finished.add("ricl-x-wrist")
    mastery.main([*args, "--stages", "ricl", "in-context", "--unseen", *unseen,
                  "--context-demos", "4", "--retrieval-camera", "wrist"])  # fmt: skip
    assert commands == [commands[0]]  # ricl-x-wrist is finished: only the evaluation runs
    settings = started
    wrist = f"{mastery.ENCODER}/wrist"
    assert settings["in-context-x-wrist-retrieve-and-play"]["encoder"] == wrist
    assert settings["in-context-x-wrist-ricl"]["checkpoint"] == str(
        tmp_path / "ckpts" / "ricl-x-wrist"
    )
    finished.discard("ricl-x-wrist")
    commands.clear()
    mastery.main([*args, "--stages", "ricl", "--retrieval-camera", "wrist"])
    assert commands[0][commands[0].index("--encoder") + 1] == wrist

    # fresh demos from elsewhere, retrieved without their finished steps: outputs tagged
    commands.clear()
    started.clear()
    fresh = tmp_path / "elsewhere-demos"
    collected(fresh, trained_on, 4)
    tagged = tmp_path / "eval" / "in-context-x-unfin-ctx-elsewhere-demos"
    evaluated(tagged)
    mastery.main([*args, "--tasks", *unseen, "--stages", "in-context", "--unseen", *trained_on,
                  "--context-demos", "4", "--context-from", str(fresh), "--unfinished-index",
                  "--methods", "ricl", "retrieve-and-play"])  # fmt: skip
    (evaluate,) = commands  # nothing collected: the demos are there
    assert evaluate[evaluate.index("--out") + 1] == str(tagged)
    for method in ("ricl", "retrieve-and-play"):
        assert (
            started[f"in-context-x-unfin-ctx-elsewhere-demos-{method}"]["index_finished_steps"]
            == "false"
        )
    assert uploads["http://in-context-x-unfin-ctx-elsewhere-demos-ricl"] == [
        (t, t, 4) for t in trained_on
    ]
    too_few = ["--context-from", str(fresh), "--context-demos", "5"]
    with pytest.raises(SystemExit, match="lacks 5 collected demos"):
        mastery.main([*args, "--tasks", *unseen, "--stages", "in-context", "--unseen",
                      *trained_on, *too_few])  # fmt: skip

    # a fresh set of initial conditions: the evaluation's seed and a tag; never a demo seed
    commands.clear()
    reseeded = tmp_path / "eval" / "in-context-x-unfin-ctx-elsewhere-demos-seed11"
    evaluated(reseeded)
    again = [*args, "--tasks", *unseen, "--stages", "in-context", "--unseen", *trained_on,
             "--context-demos", "4", "--context-from", str(fresh), "--unfinished-index",
             "--methods", "ricl"]  # fmt: skip
    mastery.main([*again, "--eval-seed", "11"])
    (evaluate,) = commands
    assert evaluate[evaluate.index("--seed") + 1] == "11"
    assert evaluate[evaluate.index("--out") + 1] == str(reseeded)
    assert "in-context-x-unfin-ctx-elsewhere-demos-seed11-ricl" in started
    with pytest.raises(SystemExit, match="is a demo seed"):
        mastery.main([*again, "--eval-seed", "5"])

    # retrieval ranked with the arm's state too: both retrieving methods, outputs tagged
    commands.clear()
    evaluated(tmp_path / "eval" / "in-context-x-unfin-sw20-ctx-elsewhere-demos")
    mastery.main([*again[:-2], "--methods", "ricl", "retrieve-and-play", "--state-weight", "20"])
    for method in ("ricl", "retrieve-and-play"):
        served = started[f"in-context-x-unfin-sw20-ctx-elsewhere-demos-{method}"]
        assert served["retrieval_state_weight"] == "20.0"


def test_mastery_calibrates_lambda_on_fresh_demos_of_trained_tasks_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished: set[str] = set()
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    trained_on = reproduce.priming()[:3]
    args = ["--name", "x", "--tasks", *trained_on, "--ricl-lambda", "1", "--stages", "calibrate"]
    with pytest.raises(SystemExit, match="not a finished training run"):
        mastery.main(args)
    finished.add("ricl-x-lam1")
    with pytest.raises(SystemExit, match="--calibration-tasks"):
        mastery.main(args)
    with pytest.raises(SystemExit, match="not among --tasks"):
        mastery.main([*args, "--calibration-tasks", reproduce.priming()[5]])
    ricl = tmp_path / "ckpts" / "ricl-x-lam1"
    ricl.mkdir(parents=True)
    (ricl / "config.json").write_text(json.dumps({"training": {}}))
    collected(tmp_path / "demos" / "x-calibrate", trained_on[:1], 4)  # one already there
    mastery.main([*args, "--calibration-tasks", *trained_on[:2], "--context-demos", "4"])
    collect, calibrate = commands
    assert collect[collect.index("--task") + 1] == trained_on[1]  # only the missing one
    assert collect[collect.index("--seed") + 1] == str(mastery.CALIBRATION_SEED)
    assert mastery.CALIBRATION_SEED not in (0, 1, 2, 3)  # the demos' and evaluations' seeds
    assert collect[collect.index("--noise") + 1] == "0"
    assert calibrate[2:5] == ["model.train", "calibrate", str(ricl)]
    assert calibrate[calibrate.index("--demos") + 1] == str(tmp_path / "demos" / "x-calibrate")
    lambdas = calibrate[calibrate.index("--lambdas") + 1 : calibrate.index("--cache-dir")]
    assert lambdas == list(mastery.CALIBRATION_LAMBDAS) and "1" in lambdas
    calibration = {"demos_dir": str(tmp_path / "demos" / "x-calibrate")}
    (ricl / "config.json").write_text(json.dumps({"training": {"calibrations": [calibration]}}))
    collected(tmp_path / "demos" / "x-calibrate", trained_on[1:2], 4)
    commands.clear()
    mastery.main([*args, "--calibration-tasks", *trained_on[:2], "--context-demos", "4"])
    assert commands == []  # calibrated on these demos already


def test_mastery_no_loss_fills_each_buffer_with_another_trained_tasks_demos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from experiments import mastery

    tasks = reproduce.priming()[:3]
    assert mastery.unrelated_buffers(tasks) == {tasks[0]: tasks[1], tasks[1]: tasks[2],
                                                tasks[2]: tasks[0]}  # fmt: skip
    commands: list[list[str]] = []
    monkeypatch.setattr(mastery, "run", lambda args, log: commands.append(args))
    for name in ("DEMOS", "CKPTS", "SERVERS", "EVAL"):
        monkeypatch.setattr(mastery, name, tmp_path / name.lower())
    monkeypatch.setattr(mastery, "trained", lambda ckpt: True)
    uploaded: dict[str, list[str]] = {}

    @contextlib.contextmanager
    def fake_server(name: str, **settings: str):
        assert settings["policy"] == "ricl"
        yield "http://no-loss"

    class FakeRest:
        def __init__(self, url: str) -> None: ...

        def __enter__(self) -> FakeRest:
            return self

        def __exit__(self, *exc: object) -> None:
            return None

        def put_task(self, task: str, prompt: str) -> None: ...

        def upload_demos(self, task: str, paths: list, progress: bool = True) -> None:
            uploaded[task] = sorted({Path(p).parent.name for p in paths})

    monkeypatch.setattr(mastery, "server", fake_server)
    monkeypatch.setattr(mastery, "RestClient", FakeRest)
    for task in tasks:
        folder = tmp_path / "demos" / "x-clean" / task
        folder.mkdir(parents=True)
        (folder / "demo_0000.npz").write_bytes(b"")
    (tmp_path / "eval" / "no-loss-x").mkdir(parents=True)
    (tmp_path / "eval" / "no-loss-x" / "results.md").write_text("table")
    mastery.main(["--name", "x", "--tasks", *tasks, "--stages", "no-loss"])
    assert uploaded == {t: [mastery.unrelated_buffers(tasks)[t]] for t in tasks}
    (evaluate,) = commands
    assert evaluate[evaluate.index("--tasks") + 1 : evaluate.index("--tasks") + 4] == tasks


def finetune_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, finished: set[str], flags: list[str]
) -> tuple[ModuleType, list, dict, list[str], list[str]]:
    """mastery's finetune stage run once (nothing really trained or served) on two unseen
    tasks with 4 context demos each: (mastery, commands, servers started, unseen, args)."""
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    started = fake_servers(mastery, monkeypatch)
    trained_on, unseen = reproduce.priming()[:2], reproduce.priming()[2:4]
    collected(tmp_path / "demos" / "x-unseen", unseen, 4)
    evaluated(tmp_path / "eval" / "in-context-x-lam1")
    args = ["--name", "x", "--tasks", *trained_on, "--unseen", *unseen, "--context-demos", "4",
            "--ricl-lambda", "1", "--heads", "chunk", "--freeze-front-end",
            "--stages", "finetune", *flags]  # fmt: skip
    mastery.main(args)
    return mastery, commands, started, unseen, args


def test_mastery_finetunes_both_networks_on_each_unseen_task_and_adds_their_cells(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished = {"base-x", "ricl-x-lam1"}
    mastery, commands, started, unseen, args = finetune_run(tmp_path, monkeypatch, finished, [])
    tunes, evaluations = commands[:4], commands[4:]
    assert [c[2:4] for c in tunes] == [["model.train", "finetune"]] * 4
    sources = [(c[c.index("--task-demos") + 1], c[c.index("--from") + 1]) for c in tunes]
    ckpts, demos = tmp_path / "ckpts", tmp_path / "demos" / "x-unseen"
    assert sources == [(str(demos / t), str(ckpts / k)) for t in unseen
                       for k in ("base-x", "ricl-x-lam1")]  # fmt: skip
    outs = [c[c.index("--out") + 1] for c in tunes]
    assert outs == [str(ckpts / f"{k}-ft" / t) for t in unseen for k in ("base-x", "ricl-x-lam1")]
    assert all("--freeze-front-end" in c and c[c.index("--heads") + 1] == "chunk" for c in tunes)
    assert len(evaluations) == 2  # one per task, both finetuned networks side by side
    for task, evaluate in zip(unseen, evaluations, strict=True):
        assert "--merge" in evaluate  # into the in-context results, beside RICL and the rest
        assert evaluate[evaluate.index("--out") + 1] == str(tmp_path / "eval" / "in-context-x-lam1")
        assert evaluate[evaluate.index("--tasks") + 1] == task
        methods = [evaluate[i + 1].split("=")[0] for i, a in enumerate(evaluate) if a == "--method"]
        assert methods == ["base-finetuned", "ricl-finetuned"]
        ricl, base = (
            started[f"finetuned-x-lam1-ricl-{task}"],
            started[f"finetuned-x-lam1-base-{task}"],
        )
        assert (
            ricl["checkpoint"] == str(ckpts / "ricl-x-lam1-ft" / task) and ricl["policy"] == "ricl"
        )
        assert base["checkpoint"] == str(ckpts / "base-x-ft" / task) and base["policy"] == "base"
        assert RecordingRest.uploads[f"http://finetuned-x-lam1-ricl-{task}"] == [(task, task, 4)]
        assert RecordingRest.uploads[f"http://finetuned-x-lam1-base-{task}"] == []
    finished.update(unseen)  # every finetuned checkpoint (named by its task) is done
    commands.clear()
    mastery.main(args)
    assert [c[2] for c in commands] == ["sim_client.evaluate"] * 2  # no finetune runs again
    finished.discard("ricl-x-lam1")
    with pytest.raises(SystemExit, match="not a finished training run"):
        mastery.main(args)


def test_mastery_finetunes_the_front_end_too_when_asked_and_only_the_named_networks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    flags = ["--finetune-front-end", "--methods", "base"]
    finished = {"base-x", "ricl-x-lam1"}
    mastery, commands, started, unseen, args = finetune_run(tmp_path, monkeypatch, finished, flags)
    tunes, evaluations = commands[:2], commands[2:]
    assert [c[c.index("--from") + 1] for c in tunes] == [str(tmp_path / "ckpts" / "base-x")] * 2
    outs = [c[c.index("--out") + 1] for c in tunes]
    assert outs == [str(tmp_path / "ckpts" / "base-x-ft-fe" / t) for t in unseen]
    assert not any("--freeze-front-end" in c for c in tunes)  # the front end trains too
    for task, evaluate in zip(unseen, evaluations, strict=True):
        methods = [evaluate[i + 1].split("=")[0] for i, a in enumerate(evaluate) if a == "--method"]
        assert methods == ["base-finetuned-fe"]
        served = started[f"finetuned-fe-x-lam1-base-{task}"]
        assert served["checkpoint"] == str(tmp_path / "ckpts" / "base-x-ft-fe" / task)
    with pytest.raises(SystemExit, match="name one"):
        mastery.main([*args, "--methods", "retrieve-and-play"])


def test_mastery_finetunes_ricl_retrieving_as_served_without_finished_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished = {"base-x", "ricl-x-lam1"}
    evaluated(tmp_path / "eval" / "in-context-x-lam1-unfin")
    _, commands, started, unseen, _ = finetune_run(
        tmp_path, monkeypatch, finished, ["--unfinished-index"]
    )
    tunes, evaluations = commands[:4], commands[4:]
    ckpts = tmp_path / "ckpts"
    outs = [c[c.index("--out") + 1] for c in tunes]
    assert outs == [
        str(ckpts / k / t) for t in unseen for k in ("base-x-ft", "ricl-x-lam1-ft-unfin")
    ]
    # the RICL-VLA's training retrieval is its serving one; the base retrieves nothing
    assert ["--unfinished-index" in c for c in tunes] == [False, True] * 2
    for task, evaluate in zip(unseen, evaluations, strict=True):
        out = evaluate[evaluate.index("--out") + 1]
        assert out == str(tmp_path / "eval" / "in-context-x-lam1-unfin")
        ricl = started[f"finetuned-x-lam1-unfin-ricl-{task}"]
        assert ricl["checkpoint"] == str(ckpts / "ricl-x-lam1-ft-unfin" / task)
        assert ricl["index_finished_steps"] == "false"
        assert "index_finished_steps" not in started[f"finetuned-x-lam1-unfin-base-{task}"]


def test_mastery_ablation_serves_ricl_with_the_first_5_and_10_context_demos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished: set[str] = set()
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    started = fake_servers(mastery, monkeypatch)
    trained_on, unseen = reproduce.priming()[:2], reproduce.priming()[2:4]
    collected(tmp_path / "demos" / "x-unseen", unseen, 20)
    evaluated(tmp_path / "eval" / "in-context-x-wrist")
    args = ["--name", "x", "--tasks", *trained_on, "--unseen", *unseen,
            "--retrieval-camera", "wrist", "--stages", "ablation"]  # fmt: skip
    with pytest.raises(SystemExit, match="not a finished training run"):
        mastery.main(args)
    finished.add("ricl-x-wrist")
    mastery.main(args)
    (evaluate,) = commands
    methods = [evaluate[i + 1] for i, a in enumerate(evaluate) if a == "--method"]
    assert methods == [f"ricl-{n}demos=http://ablation-x-wrist-{n}demos" for n in (5, 10)]
    assert "--merge" in evaluate
    assert evaluate[evaluate.index("--out") + 1] == str(tmp_path / "eval" / "in-context-x-wrist")
    for n in (5, 10):
        assert started[f"ablation-x-wrist-{n}demos"]["checkpoint"] == str(
            tmp_path / "ckpts" / "ricl-x-wrist"
        )
        uploads = RecordingRest.uploads[f"http://ablation-x-wrist-{n}demos"]
        assert uploads == [(t, t, n) for t in unseen]  # the first n of the task's 20


def test_a_driver_stopped_by_sigterm_stops_the_commands_it_started(tmp_path: Path) -> None:
    import subprocess
    import sys
    import textwrap
    import time

    pid_file = tmp_path / "child.pid"
    script = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from experiments import workdir
        from sim_client.collect import exit_on_sigterm
        workdir.LOGS = Path({str(tmp_path)!r})
        exit_on_sigterm()
        child = ("import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); "
                 "time.sleep(60)")
        workdir.run([sys.executable, "-c", child], "sleeper")
    """)
    driver = subprocess.Popen([sys.executable, "-c", script], cwd=workdir.REPO)
    deadline = time.monotonic() + 120  # a loaded machine starts Python slowly
    while not (pid_file.is_file() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    child = int(pid_file.read_text())
    driver.terminate()
    assert driver.wait(timeout=60) == 128 + 15
    with pytest.raises(ProcessLookupError):  # gone (reaped by the driver), not orphaned
        for _ in range(100):
            os.kill(child, 0)
            time.sleep(0.05)


def test_figures_read_masterys_layout_into_the_issues_results_json(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The held-out results hold the ablation's methods beside the five (mastery merges
    them there); the gate's "base" is the priming figure and no-loss's baseline."""
    drawn: list[str] = []
    monkeypatch.setattr(figures, "retrieval_figure", lambda *args: drawn.append(args[1]))

    def results(folder: Path, methods: dict) -> Path:
        folder.mkdir(parents=True)
        (folder / "results.json").write_text(json.dumps({"methods": methods}))
        return folder

    held_out = {"t": cell(20, 8, reach=20)}
    main = results(tmp_path / "main", {
        "base": {"t": cell(20, 1, reach=9)}, "retrieve-and-play": {"t": cell(20, 3, reach=12)},
        "ricl": held_out, "ricl-5demos": {"t": cell(20, 2, reach=15)},
        "ricl-10demos": {"t": cell(20, 5, reach=18)},
    })  # fmt: skip
    gate = results(tmp_path / "gate", {"base": {"p": cell(10, 7, reach=10), "q": cell(10, 9)}})
    no_loss = results(tmp_path / "no-loss", {"ricl-unrelated": {"p": cell(10, 6, reach=9)}})
    docs = tmp_path / "docs"
    figures.make_all(main=main, no_loss=no_loss, gate=gate, docs=docs,
                     server_data_dir=tmp_path, encoder_spec="efficientnet-lite0@160/wrist",
                     eval_seed=1, no_loss_tasks=("p",),
                     serving={"serve_head": "chunk", "schedule": "chunk"})  # fmt: skip
    record = json.loads((docs / "results.json").read_text())
    assert list(record["methods"]) == [
        "base", "retrieve-and-play", "ricl", "ricl-5demos", "ricl-10demos", "ricl-20demos"
    ]  # fmt: skip
    assert record["methods"]["ricl-20demos"] == held_out  # the main run is the 20-demo point
    assert record["priming"]["base"]["p"]["successes"] == 7
    assert record["no_loss"]["base"] == {"p": cell(10, 7, reach=10)}  # the gate's, same starts
    assert record["other_heads"] == {}  # the ablation is not mistaken for another method
    assert record["serving"] == {"serve_head": "chunk", "schedule": "chunk"}
    assert (docs / "results" / "ablation.png").is_file()
    assert "## The gate" in (docs / "results" / "tables.md").read_text()
    assert drawn == ["efficientnet-lite0@160/wrist"]


def test_the_calibration_figure_reads_the_checkpoints_last_calibration(tmp_path: Path) -> None:
    ckpt = tmp_path / "ricl"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"training": {}}))
    assert figures.latest_calibration(ckpt) is None  # never calibrated: nothing to draw
    old = {"head": "chunk", "chunk_l1_by_lambda": {"1.0": 0.2}, "serve_lambda": 1.0}
    scores = {"0.5": 0.12, "1.0": 0.1, "10.0": 0.26}
    last = {"demos_dir": "/w/demos/t-calibrate", "queries": 640, "head": "chunk",
            "chunk_l1_by_lambda": scores, "serve_lambda": 1.0}  # fmt: skip
    (ckpt / "config.json").write_text(json.dumps({"training": {"calibrations": [old, last]}}))
    assert figures.latest_calibration(ckpt) == last
    figures.plot_calibration(last, tmp_path / "calibration.png")
    assert iio.imread(tmp_path / "calibration.png").shape[:2] == (480, 825)  # 5.5 x 3.2 in


def test_keep_copies_the_finished_networks_into_the_repo_and_a_new_machine_restores_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from experiments import mastery

    work, repo = tmp_path / "work", tmp_path / "repo"
    monkeypatch.setattr(mastery, "CKPTS", work)
    monkeypatch.setattr(reproduce, "KEPT", repo)
    monkeypatch.setattr(reproduce, "trained", lambda ckpt: (ckpt / "done").is_file())
    first, base, ricl, served = reproduce.kept_checkpoints()
    assert (first.name, base.name) == ("base-s", "base-t")
    assert served.name == "ricl-r-lam1-wrist-rel-cue-noint"  # trained onto ricl
    (base / "model.safetensors").parent.mkdir(parents=True)
    (base / "model.safetensors").write_bytes(b"base weights")
    (work / "base-t.train").mkdir()  # optimiser state: not kept
    ricl.mkdir()
    with pytest.raises(SystemExit, match="nothing to keep"):
        reproduce.stage_keep()  # neither run is finished
    (base / "done").write_text("")
    reproduce.stage_keep()  # the base alone, before RICL is trained
    assert sorted(p.name for p in repo.iterdir()) == ["base-t"]
    (ricl / "done").write_text("")
    reproduce.stage_keep()
    assert sorted(p.name for p in repo.iterdir()) == ["base-t", "ricl-t-lam1-wrist"]
    assert (repo / "base-t" / "model.safetensors").read_bytes() == b"base weights"
    for ckpt in (base, ricl):  # a fresh machine: the work folder is gone
        for f in ckpt.iterdir():
            f.unlink()
        ckpt.rmdir()
    reproduce.restore_kept()
    assert (base / "model.safetensors").read_bytes() == b"base weights"
    assert (ricl / "done").is_file()
    (base / "model.safetensors").write_bytes(b"trained again")
    reproduce.restore_kept()  # a finished run in the work folder is never overwritten
    assert (base / "model.safetensors").read_bytes() == b"trained again"


def test_a_work_folder_without_the_gate_gets_its_committed_record_and_keeps_its_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(reproduce, "EVAL", tmp_path / "eval")
    monkeypatch.setattr(reproduce, "DOCS", tmp_path / "docs")
    record = tmp_path / "docs" / "results" / "mastery-t"
    record.mkdir(parents=True)
    (record / "results.json").write_text('{"methods": {"base": {}}}')
    reproduce.restore_gate()
    gate = reproduce.results_dirs()["gate"]
    assert json.loads((gate / "results.json").read_text()) == {"methods": {"base": {}}}
    (gate / "results.json").write_text('{"methods": {}}')  # measured here again
    reproduce.restore_gate()
    assert json.loads((gate / "results.json").read_text()) == {"methods": {}}


def test_the_drivers_chunk_heads_are_the_models() -> None:
    from experiments import mastery
    from model.model import CHUNK_HEADS

    assert mastery.CHUNK_HEADS == CHUNK_HEADS


def test_tail_neighbours_counts_pre_grasp_queries_that_retrieve_a_demos_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from experiments import tail_neighbours

    demos = tmp_path / "demos" / "t"
    demos.mkdir(parents=True)
    for i, steps in enumerate((30, 50)):
        np.savez(demos / f"demo_{i:04d}.npz", actions=np.zeros((steps, 8), np.float32))
    queries = [
        {"grasped": False, "nearest": {"demo_id": "demo-000001", "step": 25}},  # in 30's tail
        {"grasped": False, "nearest": {"demo_id": "demo-000002", "step": 25}},  # not in 50's
        {"grasped": False, "nearest": {"demo_id": "demo-000002", "step": 45}},  # in its tail
        {"grasped": True, "nearest": {"demo_id": "demo-000001", "step": 29}},  # after: not counted
        {"grasped": False, "nearest": {"demo_id": "demo-000001", "step": 29}},
    ]
    lengths = tail_neighbours.demo_lengths(demos)
    assert lengths == {"demo-000001": 30, "demo-000002": 50}
    assert tail_neighbours.tail_share([{"queries": queries}], lengths, tail=10) == (2, 3)
    episodes = tmp_path / "eval" / "episodes" / "ricl" / "t"
    episodes.mkdir(parents=True)
    (episodes / "episode_0000.json").write_text(json.dumps({"queries": queries}))
    assert tail_neighbours.main([str(tmp_path / "eval"), str(tmp_path / "demos")]) == 0
    assert "| t | 3 | 2 (67 %) |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no episodes of method base"):
        tail_neighbours.main([str(tmp_path / "eval"), str(tmp_path / "demos"), "--method", "base"])


def test_mastery_gates_the_relative_head_over_the_base_in_its_own_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cue_run = "ricl-x-rel-cue-noint"
    finished = {"base-t", "src", cue_run}
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    args = ["--name", "x", "--base", "t", "--tasks", *reproduce.priming()[:2],
            "--ricl-chunk-head", "relative", "--object-cue", "--ricl-no-interpolation",
            "--ricl-source", "src"]  # fmt: skip
    with pytest.raises(SystemExit, match="add --context-gate"):
        mastery.main([*args, "--stages", "context-gate"])
    with pytest.raises(SystemExit, match="add --object-cue"):
        mastery.main([a for a in args if a != "--object-cue"] + ["--context-gate"])
    mastery.main([*args, "--context-gate", "--stages", "ricl", "context-gate"])
    (gate,) = commands  # the ricl stage's checkpoint is finished: only the gate is made
    assert gate[2:4] == ["model.train", "gate"]
    assert gate[gate.index("--ricl") + 1].endswith(cue_run)
    assert gate[gate.index("--base") + 1].endswith("base-t")
    assert gate[gate.index("--out") + 1].endswith(f"{cue_run}-gate")
    finished.add(f"{cue_run}-gate")
    commands.clear()
    mastery.main([*args, "--context-gate", "--stages", "context-gate"])
    assert commands == []  # made once
