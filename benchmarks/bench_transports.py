"""Transport overhead side by side: the websocket, gRPC unary Infer and gRPC InferStream.

One server (`python -m server`, its own process, as deployed) with its gRPC face, a small
task uploaded over gRPC, then per
round the same DROID-sized observation (three 224x224x3 images + state) through each of
the three clients, in a shuffled order each round (interleaved, so that the machine's load
falls on all three alike). Reported per transport, p50 and p99 over the rounds after the
warm-up: round trip (client side, ``policy.infer``: encoding, the client's check, the call,
decoding), server ``infer_ms``, and overhead = round trip - ``infer_ms``; and the median
of each gRPC overhead minus the websocket's in the same round.

    .venv/bin/python benchmarks/bench_transports.py [--rounds 200] [--encoder efficientnet-lite0]
"""

from __future__ import annotations

import argparse
import random
import tempfile
import time
from collections.abc import Callable

import numpy as np
from bench_serving import percentiles, synthetic_demo
from live_server import free_port, server_process
from tqdm import tqdm

from client import schema
from client.grpc_policy import GrpcPolicy
from client.grpc_tasks import GrpcTasks
from client.websocket_policy import WebsocketPolicy

TASK = "bench"
WARM_UP = 10


def report(name: str, round_trips: list[float], infer: list[float], width: int) -> list[float]:
    """Print one transport's round trip, infer_ms and overhead percentiles; its overheads."""
    overheads = [total - inside for total, inside in zip(round_trips, infer, strict=True)]
    print(f"{name:<{width}} round trip {percentiles(round_trips)}")
    print(f"{'':<{width}} infer_ms   {percentiles(infer)}")
    print(f"{'':<{width}} overhead   {percentiles(overheads)}   (round trip - infer_ms)")
    return overheads


def timed(infer: Callable[[dict], dict], obs: dict) -> tuple[float, float]:
    """(round trip, server infer_ms) of one query, in ms."""
    start = time.perf_counter()
    reply = infer(obs)
    return 1e3 * (time.perf_counter() - start), float(reply["server_timing"]["infer_ms"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=200, help="after 10 warm-up rounds")
    parser.add_argument("--demos", type=int, default=2)
    parser.add_argument("--steps", type=int, default=30, help="steps per demo")
    parser.add_argument("--encoder", default="efficientnet-lite0@64", help="RICL_ENCODER")
    parser.add_argument("--seed", type=int, default=0, help="of the shuffled orders")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as data_dir:
        grpc_port = free_port()
        env = {"RICL_DATA_DIR": data_dir, "RICL_POLICY": "retrieve-and-play",
               "RICL_ENCODER": args.encoder, "RICL_GRPC_PORT": str(grpc_port)}  # fmt: skip
        with server_process(env, startup_timeout_s=300, entry_point=True) as (url, _):
            target = f"grpc://127.0.0.1:{grpc_port}"
            with GrpcTasks(target) as tasks:
                tasks.put_task(TASK, "pick up the cube")
                for seed in range(args.demos):
                    tasks.upload_demo(TASK, synthetic_demo(args.steps, seed))
            figures = run_rounds(url, target, args.rounds, args.seed)

    print(
        f"\nretrieve-and-play, encoder {args.encoder}, {args.demos} x {args.steps}-step demos; "
        f"{args.rounds} rounds after {WARM_UP} warm-up, interleaved in shuffled order"
    )
    overheads = {
        name: report(name, round_trips, infer, width=18)
        for name, (round_trips, infer) in figures.items()
    }
    for name in ("gRPC unary", "gRPC stream"):
        paired = np.subtract(overheads[name], overheads["websocket"])
        print(
            f"{name} overhead - websocket overhead, paired per round: "
            f"median {np.median(paired):+.2f} ms"
        )


def run_rounds(
    url: str, target: str, rounds: int, seed: int
) -> dict[str, tuple[list[float], list[float]]]:
    probe = synthetic_demo(rounds + WARM_UP, seed=999)
    websocket = WebsocketPolicy(f"{url}/infer?task={TASK}")
    unary = GrpcPolicy(target, task=TASK, streaming=False)
    stream = GrpcPolicy(target, task=TASK, streaming=True)
    clients = {"websocket": websocket, "gRPC unary": unary, "gRPC stream": stream}
    figures: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in clients}
    order = random.Random(seed)
    try:
        for step in tqdm(range(rounds + WARM_UP), desc="rounds"):
            obs = {key: probe[key][step] for key in schema.IMAGE_KEYS}
            obs[schema.STATE] = probe[schema.STATE][step]
            names = list(clients)
            order.shuffle(names)
            for name in names:
                round_trip, infer_ms = timed(clients[name].infer, obs)
                if step >= WARM_UP:
                    figures[name][0].append(round_trip)
                    figures[name][1].append(infer_ms)
    finally:
        for client in clients.values():
            client.close()
    return figures


if __name__ == "__main__":
    main()
