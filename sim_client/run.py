"""The robot loop: run a server's policy on a sim task, record videos and episode JSON.

    python -m sim_client.run --server http://127.0.0.1:8000 --task put-pink-egg-in-bowl \
        --episodes 10 --out runs/egg [--seed 1] [--realtime] [--asynchronous] \
        [--video gif|mp4|none]

Each control step the observation (three 224x224 images, state, prompt) goes to a
`client.chunking.ChunkExecutor` over a `client.websocket_policy.WebsocketPolicy`
(`?task=<task>`), or with `--server grpc://HOST:PORT` a `client.grpc_policy.GrpcPolicy`:
RICL's schedule, 3 of 15 actions per chunk, 8 once a chunk ends with the gripper closed;
actions clipped to [-1, 1], gripper binarised. With `--asynchronous` it is a
`client.chunking.AsyncChunkExecutor`: the next chunk is asked for in the background while
the current one runs. Each episode records `waits`, the control steps that had no action
ready and waited for the server. The episode ends at the task's step limit or a few steps
after success. DIR gets
`episode_0000.json` ({"success", "waypoints", "latency_ms" per query, ...}) and a
video per episode, plus `summary.json`.

Runs become demos (`client.recorder`): `--record DIR` writes every episode, each control
step's observation and executed action, as DIR/<task>/demo_NNNN.npz with its outcome in
demo_NNNN.outcome.json (`ricl upload --task TASK DIR` uploads the successful ones);
`--promote-successes` uploads each successful episode to the task as soon as it ends,
so the task's buffer grows from its own successes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.chunking import SCHEDULES, AsyncChunkExecutor, ChunkExecutor, Policy
from client.errors import ServerError, ServerUnreachable
from client.recorder import EpisodeRecorder, RecordedEpisode, RecordingExecutor, save_recorded
from client.rest import RestClient
from client.schema import CONTROL_HZ
from sim_client import tasks as task_lib
from sim_client.env import HOME_NOISE, FrankaEnv
from sim_client.episode import make_env, reset_episode
from sim_client.video import tile, with_status, write_video

log = logging.getLogger(__name__)

STEPS_AFTER_SUCCESS = 5  # keep running (and filming) briefly once the task is done


@dataclass
class PolicyEpisode:
    """What one closed-loop episode did; `to_json` is the record written to disk."""

    task: str
    seed: int
    episode: int
    success: bool = False
    waypoints: dict[str, bool] = field(default_factory=dict)
    first_step: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    queries: list[dict] = field(default_factory=list)
    waits: int = 0  # control steps with no action ready (the loop waited for a reply)
    clipped_actions: int = 0
    wall_s: float = 0.0
    error: str | None = None
    video: str | None = None
    frames: list[np.ndarray] = field(default_factory=list, repr=False)
    # --trace: per control step the TCP position, the task's aux target (where its object
    # is, where it goes) and the action executed (sim_client.trace compares it with the expert)
    trace: dict[str, list] | None = None

    def to_json(self) -> dict:
        latency = [q["latency_ms"] for q in self.queries]
        extra = {"trace": self.trace} if self.trace is not None else {}
        return {
            "task": self.task,
            "seed": self.seed,
            "episode": self.episode,
            "success": self.success,
            "waypoints": self.waypoints,
            "waypoints_reached": [w for w, hit in self.waypoints.items() if hit],
            "waypoint_first_step": self.first_step,
            "steps": self.steps,
            "num_queries": len(self.queries),
            "latency_ms": latency,
            "latency_ms_median": float(np.median(latency)) if latency else None,
            "queries": self.queries,
            "waits": self.waits,
            "clipped_actions": self.clipped_actions,
            "wall_s": round(self.wall_s, 3),
            "error": self.error,
            "video": self.video,
            **extra,
        }


def _query_record(query) -> dict:
    """The loggable part of one ChunkQuery: when, how long, what the server said."""
    timing = query.result.get("server_timing", {})
    record = {
        "step": query.step,
        "latency_ms": round(float(query.latency_ms), 3),
        "executed": query.executed,
        "started": query.started,
        "grasped": bool(query.grasped),
    }
    if isinstance(timing, dict):
        record["server_timing"] = {k: _scalar(v) for k, v in timing.items()}
    # What the RICL diagnostics need: how close retrieval got, how much the
    # interpolation layer leaned on the neighbour, whether the tokens decoded, and how far
    # the network's own output was from replaying the neighbour.
    keys = ("interpolation_weight", "decode_ok", "decode_problem", "action_head")
    for key in (*keys, "differs_from_neighbour", "context_gate"):
        if key in query.result:
            record[key] = _scalar(query.result[key])
    neighbours = query.result.get("neighbours") or []
    if neighbours and isinstance(neighbours[0], dict):
        record["nearest"] = {k: _scalar(v) for k, v in neighbours[0].items()}
    return record


def _scalar(value):
    if isinstance(value, np.generic):
        return value.item()
    return value if isinstance(value, (int, float, str, bool)) or value is None else str(value)


def run_policy_episode(
    env: FrankaEnv,
    task: task_lib.Task,
    executor: ChunkExecutor | RecordingExecutor,
    seed: int,
    episode: int,
    realtime: bool = False,
    film: bool = True,
    max_steps: int | None = None,
    trace: bool = False,
) -> PolicyEpisode:
    """One closed-loop episode from the seeded initial conditions of (task, seed, episode)."""
    obs, progress = reset_episode(env, task, seed, episode)
    executor.reset()
    record = PolicyEpisode(task=task.name, seed=seed, episode=episode)
    if trace:
        record.trace = {"tcp": [], "target": [], "action": []}
    limit = max_steps or task.max_steps
    start = time.perf_counter()
    after_success = 0
    try:
        while env.steps < limit and after_success < STEPS_AFTER_SUCCESS:
            if film:
                record.frames.append(with_status(tile(obs), list(progress.reached.values())))
            action = executor.act(obs)
            if record.trace is not None:
                _trace_step(record.trace, env, task, action)
            obs = env.step(action)
            progress.update(env)
            after_success += int(progress.success)
            if realtime:
                _pace(start, env.steps)
    except (ServerError, ServerUnreachable, ValueError) as exc:
        record.error = f"{type(exc).__name__}: {exc}"
        log.warning("episode %d of %s stopped: %s", episode, task.name, record.error)
    if film:
        record.frames.append(with_status(tile(obs), list(progress.reached.values())))
    record.wall_s = time.perf_counter() - start
    record.success = progress.success
    record.waypoints = dict(progress.reached)
    record.first_step = dict(progress.first_step)
    record.steps = env.steps
    record.clipped_actions = env.clipped_actions
    record.queries = [_query_record(q) for q in executor.queries]
    record.waits = executor.waits
    return record


def _trace_step(trace: dict[str, list], env: FrankaEnv, task: task_lib.Task, action) -> None:
    def rounded(values) -> list[float]:
        return [round(float(v), 4) for v in values]

    trace["tcp"].append(rounded(env.tcp_pos()))
    trace["target"].append(rounded(task.goal.aux_target(env)))
    trace["action"].append(rounded(np.asarray(action)))


def _pace(start: float, steps: int) -> None:
    """Sleep so that step `steps` ends at start + steps / 15 s (real-time control)."""
    delay = start + steps / CONTROL_HZ - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def save_episode(record: PolicyEpisode, out: Path, video: str) -> dict:
    """Write the episode's video (unless video == 'none') and JSON record into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    name = f"episode_{record.episode:04d}"
    if video != "none" and record.frames:
        record.video = write_video(out / f"{name}.{video}", record.frames, fps=CONTROL_HZ).name
    data = record.to_json()
    (out / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    return data


def keep_run(
    recorder: EpisodeRecorder,
    record: PolicyEpisode,
    task: task_lib.Task,
    record_dir: Path | None,
    promote: Promote | None,
) -> dict:
    """Save and/or promote the episode the recorder holds; what to add to its JSON record.

    An episode that stopped on an error is recorded (its outcome says so) but never
    promoted; a refused promotion is logged and recorded, and the run goes on."""
    info = {"task": task.name, "seed": record.seed, "episode": record.episode}
    if record.error:
        info["error"] = record.error
    run = recorder.finish(success=record.success and not record.error, **info)
    kept: dict = {}
    if run is None:
        return kept
    if record_dir is not None:
        path = save_recorded(run, record_dir / task.name, task.name, task.prompt)
        kept["recorded"] = str(path)
    if promote is not None and run.success:
        try:
            kept["promoted_demo_id"] = promote(task.name, run)
        except (ServerError, ServerUnreachable, ValueError) as exc:
            kept["promote_error"] = f"{type(exc).__name__}: {exc}"
            log.warning("episode %d of %s not promoted: %s", record.episode, task.name, exc)
    return kept


def summarise(records: list[dict]) -> dict:
    """Successes and per-waypoint counts over episodes (the docs/results.json cell)."""
    waypoints: dict[str, int] = {}
    for r in records:
        for name, hit in r["waypoints"].items():
            waypoints[name] = waypoints.get(name, 0) + int(hit)
    return {
        "episodes": len(records),
        "successes": sum(int(r["success"]) for r in records),
        "waypoints": waypoints,
    }


def waited(records: list[dict]) -> dict[str, int]:
    """Control steps run, and those with no action ready, over episodes."""
    return {"steps": sum(r["steps"] for r in records), "waits": sum(r["waits"] for r in records)}


Promote = Callable[[str, RecordedEpisode], str]  # (task, successful run) -> the new demo id


def run_episodes(
    policy: Policy,
    task: task_lib.Task,
    episodes: int,
    out: Path,
    seed: int = 0,
    realtime: bool = False,
    video: str = "mp4",
    max_steps: int | None = None,
    progress_bar: bool = True,
    schedule: str = "chunk",
    home_noise: float = HOME_NOISE,
    asynchronous: bool = False,
    record_dir: Path | None = None,
    promote: Promote | None = None,
    trace: bool = False,
) -> list[dict]:
    """Run `episodes` closed-loop episodes of `task` with `policy`; write records to `out`.

    With `record_dir` every episode is also written there as a demo with its outcome;
    with `promote` each successful one is handed to it (uploaded) as soon as it ends."""
    env = make_env(task, render=True, home_noise=home_noise)
    kind = AsyncChunkExecutor if asynchronous else ChunkExecutor
    chunks = kind(policy, schedule=schedule)
    executor: ChunkExecutor | RecordingExecutor = chunks
    recorder = EpisodeRecorder() if record_dir or promote else None
    if recorder is not None:
        executor = RecordingExecutor(chunks, recorder)
    records = []
    try:
        bar = tqdm(
            range(episodes), desc=task.name, unit="ep", disable=not progress_bar, file=sys.stderr
        )
        for i in bar:
            record = run_policy_episode(
                env, task, executor, seed, i, realtime, film=video != "none",
                max_steps=max_steps, trace=trace,
            )  # fmt: skip
            data = save_episode(record, out, video)
            if recorder is not None:
                data.update(keep_run(recorder, record, task, record_dir, promote))
                (out / f"episode_{record.episode:04d}.json").write_text(
                    json.dumps(data, indent=2) + "\n"
                )
            records.append(data)
            bar.set_postfix(success=sum(r["success"] for r in records))
    finally:
        env.close()
        if isinstance(chunks, AsyncChunkExecutor):
            chunks.close()
    summary = {"task": task.name, "seed": seed, "asynchronous": asynchronous}
    summary.update(summarise(records) | waited(records))
    if promote is not None:
        summary["promoted"] = sum(1 for r in records if r.get("promoted_demo_id"))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return records


def connect(server: str, task: str, api_key: str | None, timeout_s: float = 60.0):
    """A GrpcPolicy for grpc://HOST:PORT, else a WebsocketPolicy (ws://, http:// or a host)."""
    if server.startswith("grpc://"):
        from client.grpc_policy import GrpcPolicy

        return GrpcPolicy(server, api_key=api_key, timeout_s=timeout_s, task=task)
    from client.websocket_policy import WebsocketPolicy

    return WebsocketPolicy(server, api_key=api_key, timeout_s=timeout_s, task=task)


def rest_url(server: str) -> str:
    """The REST base URL of a server given as ws(s)://host:port/..., http(s)://... or host."""
    parts = urllib.parse.urlsplit(server if "://" in server else f"http://{server}")
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    return f"{scheme}://{parts.netloc}"


def uploader(rest: RestClient) -> Promote:
    """Promote a successful run by uploading it as a demo of its task."""

    def promote(task: str, run: RecordedEpisode) -> str:
        return str(rest.upload_demo(task, run.demo)["demo_id"])

    return promote


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--server",
        required=True,
        help="e.g. http://127.0.0.1:8000 or ws://... (websocket), grpc://127.0.0.1:50051 (gRPC)",
    )
    p.add_argument("--task", required=True, help="task name (= the server's task id)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=1, help="not the demos' seed (collect uses 0)")
    p.add_argument("--realtime", action="store_true", help="pace the loop at 15 Hz")
    p.add_argument(
        "--asynchronous",
        action="store_true",
        help="ask for the next chunk while the current one runs (client.chunking."
        "AsyncChunkExecutor); with --realtime the robot then waits only when a reply is late",
    )
    p.add_argument("--video", choices=["mp4", "gif", "none"], default="mp4")
    p.add_argument("--max-steps", type=int, default=None, help="override the task's limit")
    p.add_argument("--api-key", default=os.environ.get("RICL_API_KEY"))
    p.add_argument(
        "--record",
        type=Path,
        metavar="DIR",
        help="write every episode as a demo with its outcome: DIR/<task>/demo_NNNN.npz "
        "+ .outcome.json (upload the successes with: ricl upload --task TASK DIR)",
    )
    p.add_argument(
        "--promote-successes",
        action="store_true",
        help="upload each successful episode to the task as a demo as soon as it ends",
    )
    add_schedule_argument(p)
    add_home_noise_argument(p)
    add_trace_argument(p)
    return p


def add_trace_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trace",
        action="store_true",
        help="log each step's TCP position, task target and action in the episode JSON "
        "(compare with the expert: python -m sim_client.trace)",
    )


def add_schedule_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default="chunk",
        help="when 8 instead of 3 actions of a chunk run: 'chunk' (RICL's client: after a "
        "chunk ends closed) or 'state' (while the observed gripper holds something)",
    )


def add_home_noise_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--home-noise",
        type=float,
        default=HOME_NOISE,
        help="spread (rad per joint) of the arm's start pose around home; use the one the "
        "task's demos were collected with (their collect.json)",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    task = task_lib.get_task(args.task)
    policy = connect(args.server, task.name, args.api_key)
    rest = RestClient(rest_url(args.server), api_key=args.api_key)
    try:
        records = run_episodes(
            policy,
            task,
            args.episodes,
            args.out,
            args.seed,
            args.realtime,
            args.video,
            args.max_steps,
            schedule=args.schedule,
            home_noise=args.home_noise,
            asynchronous=args.asynchronous,
            record_dir=args.record,
            promote=uploader(rest) if args.promote_successes else None,
            trace=args.trace,
        )
    finally:
        policy.close()
        rest.close()
    s = summarise(records) | waited(records)
    print(
        f"{task.name}: {s['successes']}/{s['episodes']} successes; waypoints {s['waypoints']}; "
        f"{s['waits']} of {s['steps']} steps waited for the server"
    )
    if args.promote_successes:
        promoted = sum(1 for r in records if r.get("promoted_demo_id"))
        print(f"promoted {promoted} successful episode(s) to task {task.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
