"""``ricl``: manage tasks and demos on a ricl-serve server from the command line.

    ricl info
    ricl tasks
    ricl task create stack-cubes --prompt "stack the red cube on the blue cube"
    ricl upload --task stack-cubes demos/stack-cubes
    ricl upload --task pick-bowl --ricl-layout ricl_droid/2025-03-09_pick_up_the_bowl
    ricl upload --task pick-cube ~/datasets/pick_cube --episodes 0:20   # a LeRobotDataset root
    ricl upload --task pick-cube runs/recorded    # sim_client.run --record: the successes
    ricl demos stack-cubes
    ricl infer --task stack-cubes --npz demos/stack-cubes/demo_0000.npz --step 10

The server address and API key default to $RICL_SERVER (else http://127.0.0.1:8000)
and $RICL_API_KEY. The CLI speaks REST only: a grpc:// server is refused (exit 2).
Exit status: 0 on success, 1 when the server or the input refused, 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from client import lerobot
from client.demos import (
    Demo,
    DemoFormatError,
    TaskDir,
    iter_task_dirs,
    load_demo,
    load_ricl_demo,
    load_task_dir,
    observation_at,
    ricl_demo_paths,
    ricl_prompt_from_folder,
)
from client.errors import ServerError, ServerUnreachable
from client.recorder import read_outcome
from client.rest import RestClient
from client.schema import ACTION_DIM, STATE_DIM

DEFAULT_SERVER = "http://127.0.0.1:8000"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ricl", description="Manage tasks and demos on a ricl-serve server."
    )
    parser.add_argument(
        "--server",
        default=os.environ.get("RICL_SERVER", DEFAULT_SERVER),
        help="server base URL (default: $RICL_SERVER or %(default)s)",
    )
    parser.add_argument(
        "--api-key", default=os.environ.get("RICL_API_KEY"), help="API key ($RICL_API_KEY)"
    )
    parser.add_argument("--timeout", type=float, default=120, help="seconds per request")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    commands.add_parser("info", help="model and server metadata").set_defaults(run=cmd_info)
    commands.add_parser("tasks", help="list tasks").set_defaults(run=cmd_tasks)

    task = commands.add_parser("task", help="show, create or delete one task")
    task_commands = task.add_subparsers(dest="task_command", required=True, metavar="ACTION")
    show = task_commands.add_parser("show", help="show a task")
    show.add_argument("task_id")
    show.set_defaults(run=cmd_task_show)
    create = task_commands.add_parser("create", help="create or update a task")
    create.add_argument("task_id")
    create.add_argument("--prompt", required=True, help="the language instruction")
    create.add_argument("--description")
    create.set_defaults(run=cmd_task_create)
    delete = task_commands.add_parser("delete", help="delete a task and all its demos")
    delete.add_argument("task_id")
    delete.set_defaults(run=cmd_task_delete)

    demos = commands.add_parser("demos", help="list a task's demos")
    demos.add_argument("task_id")
    demos.set_defaults(run=cmd_demos)

    demo = commands.add_parser("demo", help="delete one demo")
    demo_commands = demo.add_subparsers(dest="demo_command", required=True, metavar="ACTION")
    demo_delete = demo_commands.add_parser("delete", help="delete a demo")
    demo_delete.add_argument("task_id")
    demo_delete.add_argument("demo_id")
    demo_delete.set_defaults(run=cmd_demo_delete)

    upload = commands.add_parser(
        "upload",
        help="upload a directory of demos (creating the task if needed)",
        description="DIR holds task.json and demo_*.npz (ours, recorded runs included), "
        "with --ricl-layout folders with processed_demo.npz (RICL's), or is a LeRobotDataset "
        "root (meta/info.json; v2.1 or v3.0), imported episode by episode: all or nothing.",
    )
    upload.add_argument("--task", required=True, dest="task_id")
    upload.add_argument("dir", type=Path, metavar="DIR")
    upload.add_argument("--prompt", help="prompt for a new task (default: DIR/task.json)")
    upload.add_argument("--description")
    upload.add_argument(
        "--ricl-layout", action="store_true", help="DIR is in RICL's processed_demo.npz layout"
    )
    upload.add_argument(
        "--include-failures",
        action="store_true",
        help="also upload recorded runs whose outcome is a failure (skipped by default)",
    )
    add_lerobot_arguments(upload)
    upload.add_argument("--no-progress", action="store_true", help="no progress bar")
    upload.set_defaults(run=cmd_upload)

    infer = commands.add_parser("infer", help="one inference on a demo step (smoke test)")
    infer.add_argument("--task", required=True, dest="task_id")
    infer.add_argument("--npz", required=True, type=Path, help="a demo npz (ours)")
    infer.add_argument("--step", type=int, default=0)
    infer.set_defaults(run=cmd_infer)
    return parser


# -- commands ---------------------------------------------------------------------------


def cmd_info(rest: RestClient, args: argparse.Namespace) -> None:
    _print_json(rest.info())


def cmd_tasks(rest: RestClient, args: argparse.Namespace) -> None:
    tasks = rest.list_tasks()
    if not tasks:
        print("no tasks; create one with: ricl task create TASK --prompt '...'")
        return
    rows = [
        (
            t.get("task_id", "?"),
            t.get("num_demos", t.get("demos", "")),
            t.get("num_steps", t.get("steps", "")),
            t.get("prompt", ""),
        )
        for t in tasks
    ]
    _print_table(("TASK", "DEMOS", "STEPS", "PROMPT"), rows)


def cmd_task_show(rest: RestClient, args: argparse.Namespace) -> None:
    _print_json(rest.get_task(args.task_id))


def cmd_task_create(rest: RestClient, args: argparse.Namespace) -> None:
    _print_json(rest.put_task(args.task_id, args.prompt, args.description))


def cmd_task_delete(rest: RestClient, args: argparse.Namespace) -> None:
    rest.delete_task(args.task_id)
    print(f"deleted task {args.task_id}")


def cmd_demos(rest: RestClient, args: argparse.Namespace) -> None:
    demos = rest.list_demos(args.task_id)
    if not demos:
        print(f"task {args.task_id} has no demos; add some with: ricl upload --task ...")
        return
    rows = [(d.get("demo_id", "?"), d.get("steps", ""), d.get("created_at", "")) for d in demos]
    _print_table(("DEMO", "STEPS", "CREATED"), rows)


def cmd_demo_delete(rest: RestClient, args: argparse.Namespace) -> None:
    rest.delete_demo(args.task_id, args.demo_id)
    print(f"deleted demo {args.demo_id} of task {args.task_id}")


def add_lerobot_arguments(upload: argparse.ArgumentParser) -> None:
    group = upload.add_argument_group("LeRobotDataset roots")
    group.add_argument(
        "--episodes", metavar="A:B", help="episode indices A to B-1 (default: every episode)"
    )
    group.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="CAMERA=KEY",
        help="which video feature is our top, side or wrist camera (repeat; default: guessed "
        "from the feature names, printed)",
    )
    group.add_argument("--state-key", default=lerobot.DEFAULT_STATE_KEY)
    group.add_argument("--action-key", default=lerobot.DEFAULT_ACTION_KEY)
    group.add_argument(
        "--tolerance-s",
        type=float,
        default=lerobot.DEFAULT_TOLERANCE_S,
        help="how far a frame's time may be from its row's timestamp (default: %(default)s)",
    )


def cmd_upload(rest: RestClient, args: argparse.Namespace) -> None:
    if lerobot.is_lerobot_root(args.dir) and not args.ricl_layout:
        _import_lerobot(rest, args)
        return
    if args.ricl_layout:
        prompt, demos = _ricl_upload_plan(args.dir, args.prompt)
    else:
        prompt, demos = _our_upload_plan(args.dir, args.task_id, args.prompt, args.include_failures)
    _ensure_task(rest, args.task_id, prompt, args.description, args.dir)
    results = rest.upload_demos(args.task_id, demos, progress=not args.no_progress)
    steps = sum(int(r.get("steps", 0)) for r in results)
    print(f"uploaded {len(results)} demo(s), {steps} steps, to task {args.task_id}")


def cmd_infer(rest: RestClient, args: argparse.Namespace) -> None:
    obs = observation_at(load_demo(args.npz), args.step)
    result = rest.infer(args.task_id, obs)
    printable = {
        key: value.round(4).tolist() if isinstance(value, np.ndarray) else value
        for key, value in result.items()
        if key != "query_actions"
    }
    _print_json(printable)


def _import_lerobot(rest: RestClient, args: argparse.Namespace) -> None:
    """A LeRobotDataset's episodes as demos, all or nothing: a refused episode undoes the
    import (its demos, and the task when the import created it)."""
    info = rest.info()
    plan = lerobot.plan_import(
        args.dir,
        cameras=_camera_options(args.camera),
        state_key=args.state_key,
        action_key=args.action_key,
        episodes=args.episodes,
        state_dim=int(info.get("state_dim", STATE_DIM)),
        action_dim=int(info.get("action_dim", ACTION_DIM)),
        tolerance_s=args.tolerance_s,
    )
    dataset = plan.dataset
    print(
        f"LeRobotDataset {dataset.version}, {len(plan.episodes)} of {len(dataset.episodes)} "
        f"episode(s) at {dataset.fps:g} fps; cameras: "
        + ", ".join(f"{camera}={key}" for camera, key in plan.cameras.items())
        + f"; state={plan.state_key}, actions={plan.action_key}"
    )
    prompt = args.prompt or next((e.tasks[0] for e in plan.episodes if e.tasks), None)
    created = _ensure_task(rest, args.task_id, prompt, args.description, args.dir)
    demo_ids: list[str] = []
    bar = tqdm(
        plan.episodes, desc=f"import {args.task_id}", unit="episode", disable=args.no_progress
    )
    episode = plan.episodes[0]
    try:
        for episode in bar:
            demo = lerobot.load_episode(plan, episode)
            demo_ids.append(str(rest.upload_demo(args.task_id, demo)["demo_id"]))
    except BaseException as exc:
        exc.add_note(f"while importing episode {episode.index} of {args.dir}")
        exc.add_note(_roll_back(rest, args.task_id, demo_ids, created))
        raise
    finally:
        bar.close()
    print(f"imported {len(demo_ids)} episode(s) as demos of task {args.task_id}")


def _camera_options(values: Sequence[str]) -> dict[str, str]:
    cameras = {}
    for value in values:
        camera, sep, key = value.partition("=")
        if not sep or not key:
            raise DemoFormatError(
                f"--camera {value!r}: use CAMERA=KEY, e.g. --camera top=observation.images.top"
            )
        cameras[camera] = key
    return cameras


def _roll_back(rest: RestClient, task_id: str, demo_ids: Sequence[str], created: bool) -> str:
    """Undo a failed import: its demos, and the task when the import created it."""
    try:
        if created:
            rest.delete_task(task_id)
            return f"nothing kept: deleted task {task_id!r}, which this import had created"
        for demo_id in demo_ids:
            rest.delete_demo(task_id, demo_id)
    except (ServerError, ServerUnreachable) as exc:
        return (
            f"could not undo the import ({exc}): remove demos {list(demo_ids)} of task "
            f"{task_id!r} with `ricl demo delete`"
        )
    return f"nothing kept: removed the {len(demo_ids)} demo(s) this import had uploaded"


def _ensure_task(
    rest: RestClient, task_id: str, prompt: str | None, description: str | None, source: Path
) -> bool:
    """Create the task when the server lacks it; True when created here."""
    if rest.find_task(task_id) is not None:
        return False
    if not prompt:
        raise DemoFormatError(
            f"task {task_id!r} does not exist and there is no prompt to create it: "
            f"pass --prompt or put a 'prompt' in {source / 'task.json'}"
        )
    rest.put_task(task_id, prompt, description)
    print(f"created task {task_id} (prompt: {prompt!r})")
    return True


# -- upload plans: what to send, checked before anything goes to the server ---------------


def _our_upload_plan(
    directory: Path, task_id: str, prompt: str | None, include_failures: bool = False
) -> tuple[str | None, Sequence[Path]]:
    task_dir = _find_task_dir(directory, task_id)
    if not task_dir.demo_paths:
        raise DemoFormatError(
            f"{directory}: no demo_*.npz files; expected DIR/task.json and DIR/demo_0000.npz, "
            "... (use --ricl-layout for RICL's processed_demo.npz folders)"
        )
    paths = list(task_dir.demo_paths)
    if not include_failures:
        paths = _skip_failed_runs(paths)
    for path in paths:
        load_demo(path)  # every demo checked before the first upload
    return prompt or task_dir.prompt, paths


def _skip_failed_runs(paths: Sequence[Path]) -> list[Path]:
    """Recorded runs (client.recorder) whose outcome is a failure are left out, and said."""
    kept = [path for path in paths if (read_outcome(path) or {"success": True})["success"]]
    if len(kept) < len(paths):
        print(
            f"skipping {len(paths) - len(kept)} recorded run(s) that failed "
            "(their .outcome.json says so; --include-failures uploads them too)"
        )
    if not kept:
        raise DemoFormatError(
            f"every demo in {paths[0].parent} is a failed recorded run; nothing to upload "
            "(pass --include-failures to upload them anyway)"
        )
    return kept


def _find_task_dir(directory: Path, task_id: str) -> TaskDir:
    """DIR itself, or DIR/<task_id> when DIR is a root of several task directories."""
    task_dir = load_task_dir(directory, task_id)
    if not task_dir.demo_paths and (directory / task_id).is_dir():
        return load_task_dir(directory / task_id, task_id)
    if not task_dir.demo_paths:
        others = [t.task_id for t in iter_task_dirs(directory)]
        if others:
            raise DemoFormatError(
                f"{directory} holds task directories {others}, none named {task_id!r}"
            )
    return task_dir


def _ricl_upload_plan(directory: Path, prompt: str | None) -> tuple[str | None, _LazyDemos]:
    paths = ricl_demo_paths(directory)
    if not paths:
        raise DemoFormatError(
            f"{directory}: no processed_demo.npz found below it; RICL's layout is "
            "DIR/<demo folder>/processed_demo.npz"
        )
    first = load_ricl_demo(paths[0], prompt)  # checks the layout before creating anything
    task_prompt = prompt or first.get("prompt") or ricl_prompt_from_folder(directory.name)
    return task_prompt, _LazyDemos(paths, lambda path: load_ricl_demo(path, prompt))


class _LazyDemos:
    """Demos loaded one at a time while uploading (RICL demos are ~100 MB each)."""

    def __init__(self, paths: Sequence[Path], load: Callable[[Path], Demo]) -> None:
        self._paths = paths
        self._load = load

    def __len__(self) -> int:
        return len(self._paths)

    def __iter__(self) -> Iterator[Demo]:
        return (self._load(path) for path in self._paths)


# -- output -----------------------------------------------------------------------------


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2, default=str))


def _print_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    table = [tuple(str(cell) for cell in row) for row in [header, *rows]]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        print(
            "  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip()
        )


GRPC_REFUSAL = (
    "the ricl CLI speaks REST: give the server's HTTP address (--server http://HOST:8000, "
    "or $RICL_SERVER); for gRPC use client.grpc_tasks.GrpcTasks from Python, or grpcurl"
)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.server.startswith("grpc://"):
        print(f"ricl: error: {GRPC_REFUSAL}", file=sys.stderr)
        return 2
    try:
        with RestClient(args.server, api_key=args.api_key, timeout_s=args.timeout) as rest:
            args.run(rest, args)
    except (ServerError, ServerUnreachable, DemoFormatError) as exc:
        print(f"ricl: error: {exc}", file=sys.stderr)
        for note in getattr(exc, "__notes__", []):
            print(f"ricl: {note}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ricl: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
