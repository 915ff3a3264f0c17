"""Transport overhead against a minimal openpi-style server, side by side in one run.

The reference is what openpi's websocket policy server does, and nothing more: on connect
it sends its metadata, then per message it unpacks msgpack-numpy, calls the policy on the
event loop, and packs the reply with the policy's time in ``server_timing.infer_ms``. Its
policy returns a zero chunk, so its ``infer_ms`` is ~0. Ours is the real server
(``python -m server``, the retrieve-and-play engine, one small task found from the
prompt). Each server runs in its own process, as both are deployed (run in threads of the
benchmark's process, they would share its GIL with each other and the client). Both are driven by
openpi's own PyPI client (``openpi_client.WebsocketClientPolicy``) with the same
DROID-sized observation (openpi's DROID keys: three 224x224x3 images, joint and gripper
positions, prompt), interleaved in a shuffled order each round. Reported per server, p50
and p99 after the warm-up: round trip, ``infer_ms`` and overhead = round trip -
``infer_ms`` (for ours also ``queue_ms``, the part of it spent handing the query to the
inference worker); then the ratio of the overhead medians (issue 12's target: ours <=
1.5x the reference's).

    .venv/bin/python benchmarks/bench_openpi_overhead.py [--rounds 300]
    (.venv/bin/python benchmarks/bench_openpi_overhead.py --serve-reference PORT: only the
    reference, in the foreground; the benchmark starts it so)
"""

from __future__ import annotations

import argparse
import asyncio
import random
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from bench_serving import droid_observation, percentiles, synthetic_demo
from bench_transports import WARM_UP, report
from live_server import free_port, server_process
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from tqdm import tqdm
from websockets.asyncio.server import serve

from client.rest import RestClient

TASK, PROMPT = "bench", "pick up the cube"
HORIZON, ACTION_DIM = 15, 8


async def _reference_session(websocket) -> None:
    packer = msgpack_numpy.Packer()
    await websocket.send(packer.pack({"server": "minimal openpi-style reference"}))
    async for message in websocket:
        observation = msgpack_numpy.unpackb(message)
        started = time.perf_counter()
        actions = _zero_policy(observation)
        infer_ms = 1e3 * (time.perf_counter() - started)
        await websocket.send(
            packer.pack({"actions": actions, "server_timing": {"infer_ms": infer_ms}})
        )


def _zero_policy(observation: dict) -> np.ndarray:
    if "observation/joint_position" not in observation:
        raise ValueError("not a DROID observation")
    return np.zeros((HORIZON, ACTION_DIM), np.float32)


async def serve_reference(port: int) -> None:
    async with serve(_reference_session, "127.0.0.1", port, compression=None, max_size=None):
        print("ready", flush=True)
        await asyncio.Future()  # until killed


@contextmanager
def reference_server() -> Iterator[int]:
    """The reference in its own process on a free loopback port; yields the port."""
    port = free_port()
    command = [sys.executable, __file__, "--serve-reference", str(port)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        if process.stdout is None or process.stdout.readline().strip() != "ready":
            raise RuntimeError("the reference server did not start")
        yield port
    finally:
        process.kill()
        process.wait(10)


@contextmanager
def our_server(encoder: str) -> Iterator[int]:
    """`python -m server` (retrieve-and-play) in its own process with one small task of
    two demos; yields its port."""
    with tempfile.TemporaryDirectory() as data_dir:
        env = {"RICL_DATA_DIR": data_dir, "RICL_POLICY": "retrieve-and-play",
               "RICL_ENCODER": encoder, "RICL_GRPC_PORT": "0"}  # fmt: skip
        with server_process(env, startup_timeout_s=300, entry_point=True) as (url, _):
            with RestClient(url) as rest:
                rest.put_task(TASK, PROMPT)
                for seed in range(2):
                    rest.upload_demo(TASK, synthetic_demo(30, seed))
            yield int(url.rsplit(":", 1)[1])


def timed(infer, obs: dict) -> tuple[float, float, float]:
    """(round trip, server infer_ms, server queue_ms: submitted to the worker) in ms."""
    start = time.perf_counter()
    timing = infer(obs)["server_timing"]
    round_trip = 1e3 * (time.perf_counter() - start)
    return round_trip, float(timing["infer_ms"]), float(timing.get("queue_ms", 0.0))


def run_rounds(ours: int, reference: int, rounds: int, seed: int) -> dict[str, tuple[list, ...]]:
    probe = synthetic_demo(rounds + WARM_UP, seed=999)
    clients = {
        "ricl-serve": WebsocketClientPolicy("127.0.0.1", ours),
        "reference": WebsocketClientPolicy("127.0.0.1", reference),
    }
    figures: dict[str, tuple[list, ...]] = {name: ([], [], []) for name in clients}
    order = random.Random(seed)
    for step in tqdm(range(rounds + WARM_UP), desc="rounds"):
        obs = droid_observation(probe, step, PROMPT)
        names = list(clients)
        order.shuffle(names)
        for name in names:
            if step >= WARM_UP:
                measured = timed(clients[name].infer, obs)
                for values, value in zip(figures[name], measured, strict=True):
                    values.append(value)
            else:
                clients[name].infer(obs)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=300, help="after 10 warm-up rounds")
    parser.add_argument("--encoder", default="efficientnet-lite0@64", help="RICL_ENCODER")
    parser.add_argument("--seed", type=int, default=0, help="of the shuffled orders")
    parser.add_argument("--serve-reference", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_reference:
        asyncio.run(serve_reference(args.serve_reference))
        return
    with our_server(args.encoder) as ours, reference_server() as reference:
        figures = run_rounds(ours, reference, args.rounds, args.seed)
    print(f"\nopenpi_client.WebsocketClientPolicy, DROID observation (3 x 224x224x3 + joints); "
          f"{args.rounds} rounds after {WARM_UP} warm-up, interleaved, shuffled")  # fmt: skip
    overhead = {}
    for name, (round_trips, infer, queue) in figures.items():
        overhead[name] = report(name, round_trips, infer, width=11)
        if name == "ricl-serve":  # of the overhead: the hop from the event loop to the worker
            print(f"{'':<11} queue_ms   {percentiles(queue)}")
    ratio = np.median(overhead["ricl-serve"]) / np.median(overhead["reference"])
    print(f"overhead ratio ricl-serve / reference (medians): {ratio:.2f}x (target <= 1.5x)")


if __name__ == "__main__":
    main()
