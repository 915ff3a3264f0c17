"""Server-side infer latency of the RICL-VLA vs its base VLA, through the real server.

    python -m benchmarks.bench_model_latency --ricl CKPT --base CKPT --task-demos DIR/<task> \
        [--queries 200] [--threads 2] [--buffer-from DIR/<other task>]

For each checkpoint: start the FastAPI app in-process (TestClient), create the
task, upload its demos (the store computes their features); then send one query
at a time (three 224x224 images, state, prompt: steps of the task's first demo)
over POST /v1/tasks/<task>/infer to each server in turn, the order swapped every
query, and read the server's own timing (``server_timing``: encoder, retrieval,
policy; ``infer_ms`` is their total). Prints p50/p99 per stage, the action tokens
decoded, RICL / base as a ratio of the p50s and as the median of each query's pair.
``--buffer-from``: the task's buffer holds that other task's demos instead (under this
task's id and prompt, as the no-loss check's), where a gated RICL-VLA (model.gate) declines
its demos and serves the base's chunk: what such a query costs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from client.wire import packb, unpackb
from model.data import IMAGE_KEYS, STATE_KEY, read_task
from model.gate import THRESHOLD

MSGPACK = {"content-type": "application/msgpack"}


@contextmanager
def served_task(
    kind: str,
    checkpoint: Path,
    task_dir: Path,
    buffer_demos: int,
    buffer_from: Path | None = None,
    **settings: Any,
) -> Iterator[tuple[Any, str, list[dict]]]:
    """The real app in-process with the task's demos 1.. uploaded (``buffer_from``: that
    folder's demos 1.. instead); yields the client, the task id and demo 0's steps as
    observations (three images, state, prompt)."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    task_id, prompt, paths = read_task(task_dir)
    if buffer_from is not None:
        paths = paths[:1] + read_task(buffer_from)[2][1:]
    demos = []
    for path in paths[: buffer_demos + 1]:
        with np.load(path, allow_pickle=False) as npz:
            demos.append({k: npz[k] for k in npz.files})
    with tempfile.TemporaryDirectory() as data_dir:
        config = Settings(
            data_dir=Path(data_dir),
            policy=kind,
            checkpoint=checkpoint,
            inference_workers=1,
            batch_window_ms=0.0,
            grpc_port=0,  # served over HTTP here, and two apps may be up at once
            **settings,
        )
        with TestClient(create_app(config)) as client:
            client.put(f"/v1/tasks/{task_id}", json={"prompt": prompt})
            for demo in demos[1:]:  # demo 0 is the query stream, the rest the buffer
                response = client.post(
                    f"/v1/tasks/{task_id}/demos", content=packb(demo), headers=MSGPACK
                )
                response.raise_for_status()
            stream = demos[0]
            observations = []
            for step in range(len(stream[STATE_KEY])):
                obs = {key: stream[key][step] for key in IMAGE_KEYS}
                obs[STATE_KEY] = stream[STATE_KEY][step]
                obs["prompt"] = prompt
                observations.append(obs)
            yield client, task_id, observations


def infer(client: Any, task_id: str, obs: dict) -> dict:
    response = client.post(f"/v1/tasks/{task_id}/infer", content=packb(obs), headers=MSGPACK)
    response.raise_for_status()
    return unpackb(response.content)


def percentiles(values: list[float]) -> dict[str, float]:
    return {
        "p50": round(float(np.percentile(values, 50)), 2),
        "p99": round(float(np.percentile(values, 99)), 2),
    }


def run_interleaved(
    servers: dict[str, Path],
    task_dir: Path,
    queries: int,
    warmup: int,
    buffer_demos: int,
    buffer_from: Path | None = None,
) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    """Both servers up at once, each query sent to each in turn (the order swapped every
    query), so that the machine's load drifts hit both alike: per server its replies (in
    query order) and its /v1/info."""
    with contextlib.ExitStack() as stack:
        served = {
            kind: stack.enter_context(served_task(kind, ckpt, task_dir, buffer_demos, buffer_from))
            for kind, ckpt in servers.items()
        }
        replies: dict[str, list[dict]] = {kind: [] for kind in servers}
        kinds = list(servers)
        for i in range(warmup + queries):
            for kind in kinds if i % 2 == 0 else kinds[::-1]:
                client, task_id, stream = served[kind]
                reply = infer(client, task_id, stream[i % len(stream)])
                if i >= warmup:
                    replies[kind].append(reply)
        infos = {kind: served[kind][0].get("/v1/info").json() for kind in servers}
    return replies, infos


def summarise(kind: str, replies: list[dict], info: dict, task_dir: Path, demos: int) -> dict:
    timings = [r["server_timing"] for r in replies]

    def pct(key: str) -> dict[str, float]:
        return percentiles([t[key] for t in timings])

    return {
        "policy": kind,
        "checkpoint": info.get("checkpoint"),
        "parameters": info.get("model", {}).get("parameters"),
        "buffer_demos": min(demos, len(read_task(task_dir)[2]) - 1),
        "queries": len(replies),
        "infer_ms": pct("infer_ms"),
        "encode_ms": pct("encode_ms"),
        "retrieval_ms": pct("retrieval_ms"),
        "policy_ms": pct("policy_ms"),
        "action_tokens_mean": float(np.mean([r.get("action_tokens", 0) for r in replies])),
        "interpolation_weight_mean": float(
            np.mean([r.get("interpolation_weight", 0.0) for r in replies])
        ),
        # a gated RICL-VLA: the share of queries whose demos it declined (the base's chunk)
        "declined_share": _declined_share(replies),
    }


def _declined_share(replies: list[dict]) -> float | None:
    gates = [r["context_gate"] for r in replies if "context_gate" in r]
    return float(np.mean(np.array(gates) < THRESHOLD)) if gates else None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ricl", type=Path, required=True)
    parser.add_argument("--base", type=Path, required=True)
    parser.add_argument("--task-demos", type=Path, required=True)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--buffer-demos", type=int, default=19, help="demos in the task")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--buffer-from", type=Path, help="another task's demos in the buffer")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    began = time.time()
    servers = {"ricl": args.ricl, "base": args.base}
    replies, infos = run_interleaved(
        servers, args.task_demos, args.queries, args.warmup, args.buffer_demos, args.buffer_from
    )
    ricl, base = (
        summarise(kind, replies[kind], infos[kind], args.task_demos, args.buffer_demos)
        for kind in servers
    )
    results = [ricl, base]
    # each query's two timings were taken back to back: their ratio's median drifts least
    infer_ms = {kind: np.array([r["server_timing"]["infer_ms"] for r in replies[kind]])
                for kind in servers}  # fmt: skip
    paired = np.median(infer_ms["ricl"] / infer_ms["base"])
    print(
        json.dumps(
            {
                "torch_threads": torch.get_num_threads(),
                "load_average_1min": os.getloadavg()[0],
                "results": results,
                "ricl_over_base_p50": round(ricl["infer_ms"]["p50"] / base["infer_ms"]["p50"], 3),
                "ricl_over_base_paired_median": round(float(paired), 3),
                "ricl_over_base_policy_p50": round(
                    ricl["policy_ms"]["p50"] / base["policy_ms"]["p50"], 3
                ),
                "wall_s": round(time.time() - began, 1),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
