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

from experiments import figures, reproduce


def cell(episodes: int, successes: int, **waypoints: int) -> dict:
    return {"episodes": episodes, "successes": successes, "waypoints": waypoints}


def test_every_method_of_the_issue_is_evaluated_on_every_held_out_task() -> None:
    main = [e for e in reproduce.evaluations() if e.out == reproduce.MAIN]
    methods = {e.method for e in main} - {f"ricl-{h}-head" for h in reproduce.HEADS}
    assert methods == {"base", "retrieve-and-play", "ricl", "ricl-finetuned", "base-finetuned"}
    for method in methods:
        covered = sorted(t for e in main if e.method == method for t in e.tasks)
        assert covered == sorted(reproduce.held_out())


def test_finetuned_runs_serve_their_own_task_checkpoint() -> None:
    assert len(reproduce.selected(["ricl-finetuned-*"])) == len(reproduce.held_out())
    assert [e.name for e in reproduce.selected(["ricl"])] == ["ricl"]  # exact unless a pattern
    for e in reproduce.selected(["ricl-finetuned-*"]):
        (task,) = e.tasks
        assert e.settings["checkpoint"].endswith(f"ricl-ft/{task}")
        assert e.settings["policy"] == "ricl"
    assert not reproduce.selected(["nothing-is-called-this"])


def test_done_needs_every_task_at_the_asked_episode_count(tmp_path: Path) -> None:
    run = reproduce.Evaluation("x", "ricl", tmp_path, ("a", "b"), "held-out", {})
    assert not reproduce.done(run, 10)
    (tmp_path / "results.json").write_text(json.dumps({"methods": {"ricl": {"a": cell(10, 1)}}}))
    assert not reproduce.done(run, 10)
    cells = {"a": cell(10, 1), "b": cell(10, 0)}
    (tmp_path / "results.json").write_text(json.dumps({"methods": {"ricl": cells}}))
    assert reproduce.done(run, 10)
    assert not reproduce.done(run, 20)


def test_a_run_stopped_after_its_front_end_stage_is_resumed_not_restarted(
    tmp_path: Path,
) -> None:
    out = tmp_path / "base-x"
    assert reproduce.resume_flag(out) == []  # nothing yet: a fresh run
    out.mkdir()
    (out / "config.json").write_text("{}")  # saved once the front end was trained
    assert reproduce.resume_flag(out) == ["--resume"]
    (out / "config.json").unlink()
    (tmp_path / "base-x.train").mkdir()  # optimiser state of a periodic checkpoint
    assert reproduce.resume_flag(out) == ["--resume"]


def test_unrelated_demos_never_come_from_the_task_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(reproduce, "WORK", tmp_path)
    monkeypatch.setattr(reproduce, "DEMOS", tmp_path / "demos")
    for name in reproduce.priming()[:4]:
        folder = tmp_path / "demos" / reproduce.PRIMING_SETS[0].name / name
        folder.mkdir(parents=True)
        for i in range(3):
            (folder / f"demo_{i:04d}.npz").write_bytes(name.encode())
    task = reproduce.priming()[0]
    folder = reproduce.unrelated_demos(task, 5)
    chosen = json.loads((folder / "sources.json").read_text())
    assert len(chosen) == 5 and all(f"/{task}/" not in p for p in chosen)
    assert len(list(folder.glob("demo_*.npz"))) == 5
    again = json.loads((reproduce.unrelated_demos(task, 5) / "sources.json").read_text())
    assert again == chosen  # seeded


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


def test_the_served_head_is_chosen_on_priming_tasks_by_success_then_waypoints() -> None:
    assert reproduce.choose({"tokens": (0.0, 0.5), "chunk": (0.1, 0.0)}) == "chunk"
    assert reproduce.choose({"tokens": (0.1, 0.2), "chunk": (0.1, 0.3)}) == "chunk"
    assert reproduce.choose({"tokens": (0.1, 0.3), "chunk": (0.1, 0.3)}) == "tokens"
    gate = reproduce.gate_evaluations()
    assert {e.method for e in gate} >= {f"base-{h}" for h in reproduce.HEADS}
    assert {e.schedule for e in gate} == {"chunk", "state"}  # both deploy schedules compared
    hidden = [e for e in gate if e.settings.get("hide_joints") == "true"]
    assert [e.method for e in hidden] == ["base-chunk-hidden-joints"]
    assert len({e.method for e in gate}) == len(gate) == len(reproduce.GATE_CANDIDATES)
    (only,) = reproduce.gate_evaluations(["chunk/chunk/hidden-joints"])
    assert only == hidden[0]
    with pytest.raises(SystemExit, match="no gate candidate"):
        reproduce.gate_candidates(["chunk/sideways"])
    for e in gate:
        assert sorted(e.tasks) == sorted(reproduce.priming())  # every priming task
        assert not set(e.tasks) & set(reproduce.held_out())  # and no held-out one
        assert e.episodes == reproduce.GATE_EPISODES and e.settings["policy"] == "base"
    assert reproduce.EVAL_SEED not in {s.seed for s in reproduce.PRIMING_SETS}  # unseen starts
    assert not {e.name for e in reproduce.selected(None)} & {e.name for e in gate}


def test_the_ablation_and_no_loss_runs() -> None:
    ablation = [e for e in reproduce.evaluations() if e.out == reproduce.ABLATION]
    assert {e.method for e in ablation} == {"ricl-5demos", "ricl-10demos"}
    assert all(sorted(e.tasks) == sorted(reproduce.held_out()) for e in ablation)
    for n in (5, 10):
        assert set(reproduce.expected_buffers(f"held-out-{n}demos").values()) == {n}
    (no_loss,) = reproduce.selected(["no-loss-ricl"])
    assert set(no_loss.tasks) <= set(reproduce.priming())
    assert no_loss.settings["policy"] == "ricl"
    # sim_client.evaluate reads --method NAME=URL: a name must not contain "="
    assert all("=" not in e.method for e in reproduce.evaluations())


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
    commands.clear()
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


def test_mastery_finetunes_both_networks_on_each_unseen_task_and_adds_their_cells(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished = {"base-x", "ricl-x-lam1"}
    mastery, commands = mastery_without_runs(tmp_path, monkeypatch, finished)
    started = fake_servers(mastery, monkeypatch)
    trained_on, unseen = reproduce.priming()[:2], reproduce.priming()[2:4]
    collected(tmp_path / "demos" / "x-unseen", unseen, 4)
    evaluated(tmp_path / "eval" / "in-context-x-lam1")
    args = ["--name", "x", "--tasks", *trained_on, "--unseen", *unseen, "--context-demos", "4",
            "--ricl-lambda", "1", "--heads", "chunk", "--freeze-front-end",
            "--stages", "finetune"]  # fmt: skip
    mastery.main(args)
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
        from experiments import reproduce
        reproduce.LOGS = Path({str(tmp_path)!r})
        reproduce.stop_cleanly_on_sigterm()
        child = ("import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); "
                 "time.sleep(60)")
        reproduce.run([sys.executable, "-c", child], "sleeper")
    """)
    driver = subprocess.Popen([sys.executable, "-c", script], cwd=reproduce.REPO)
    deadline = time.monotonic() + 30
    while not (pid_file.is_file() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    child = int(pid_file.read_text())
    driver.terminate()
    assert driver.wait(timeout=10) == 128 + 15
    with pytest.raises(ProcessLookupError):  # gone (reaped by the driver), not orphaned
        for _ in range(100):
            os.kill(child, 0)
            time.sleep(0.05)
