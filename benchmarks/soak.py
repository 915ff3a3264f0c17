"""Bounded soak test on loopback: N simulated robots against one server process.

Each robot is a thread with its own websocket, sending DROID-sized observations
(three 224x224x3 images + state) at a fixed rate (default 5 Hz: RICL's 3 of 15
actions at 15 Hz). Reports throughput, p50/p99 latency, errors and the server's
resident memory over time, and plots them. With ``--saturate`` the robots send
back to back instead, once with batching and once serially (max_batch 1, one
worker), to compare throughput side by side.

    .venv/bin/python benchmarks/soak.py --robots 8 --hz 5 --seconds 60
    .venv/bin/python benchmarks/soak.py --robots 8 --saturate --seconds 30
    (add --policy ricl --checkpoint DIR for the RICL-VLA)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_serving import synthetic_demo
from live_server import server_process

from client import schema
from client.errors import ServerError
from client.rest import RestClient
from client.websocket_policy import WebsocketPolicy


@dataclass
class RobotLog:
    sent_at: list[float] = field(default_factory=list)  # seconds since start
    latency_ms: list[float] = field(default_factory=list)
    batch_size: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def sample_memory(
    pid: int, threads: list[threading.Thread], start: float, every_s: float = 1.0
) -> list[tuple[float, float]]:
    """(seconds since ``start``, the server's RSS in MB) every ``every_s`` until every
    thread has finished (they are joined on return)."""
    memory = []
    while any(t.is_alive() for t in threads):
        memory.append((time.perf_counter() - start, rss_mb(pid)))
        time.sleep(every_s)
    for thread in threads:
        thread.join()
    return memory


def robot(
    url: str, seed: int, hz: float | None, start: float, stop_at: float, log: RobotLog
) -> None:
    probe = synthetic_demo(50, seed=1000 + seed)
    period = 1.0 / hz if hz else 0.0
    with WebsocketPolicy(f"{url}/infer?task=soak", timeout_s=30) as policy:
        tick = time.perf_counter()
        step = 0
        while time.perf_counter() < stop_at:
            obs = {key: probe[key][step % 50] for key in schema.IMAGE_KEYS}
            obs[schema.STATE] = probe[schema.STATE][step % 50]
            sent = time.perf_counter()
            try:
                result = policy.infer(obs)
                log.latency_ms.append(1e3 * (time.perf_counter() - sent))
                log.batch_size.append(int(result["server_timing"].get("batch_size", 1)))
                log.sent_at.append(sent - start)
            except (ServerError, TimeoutError, OSError) as exc:
                log.errors.append(f"{type(exc).__name__}: {exc}"[:200])
            step += 1
            if period:
                tick += period
                time.sleep(max(0.0, tick - time.perf_counter()))


def load_stats(logs: list[RobotLog], seconds: float) -> dict:
    """Queries, throughput, latency percentiles, batch sizes and errors of the robots' logs."""
    latencies = np.concatenate([log.latency_ms for log in logs])
    batches = np.concatenate([log.batch_size for log in logs])
    return {
        "queries": len(latencies),
        "throughput_qps": len(latencies) / seconds,
        "p50_ms": float(np.percentile(latencies, 50)) if len(latencies) else None,
        "p99_ms": float(np.percentile(latencies, 99)) if len(latencies) else None,
        "mean_batch": float(batches.mean()) if len(batches) else None,
        "errors": sum(len(log.errors) for log in logs),
        "first_errors": [e for log in logs for e in log.errors][:5],
    }


def run_load(url: str, pid: int, robots: int, hz: float | None, seconds: float) -> dict:
    logs = [RobotLog() for _ in range(robots)]
    start = time.perf_counter()
    stop_at = start + seconds
    threads = [
        threading.Thread(target=robot, args=(url, i, hz, start, stop_at, logs[i]))
        for i in range(robots)
    ]
    for thread in threads:
        thread.start()
    memory = sample_memory(pid, threads, start)
    return {
        "robots": robots,
        "hz": hz,
        "seconds": seconds,
        **load_stats(logs, seconds),
        "memory_mb": memory,
        "timeline": [
            (t, ms) for log in logs for t, ms in zip(log.sent_at, log.latency_ms, strict=True)
        ],
    }


def start_server(data_dir: str, args: argparse.Namespace, serial: bool):
    env = {"RICL_DATA_DIR": data_dir, "RICL_POLICY": args.policy}
    if args.checkpoint:
        env["RICL_CHECKPOINT"] = args.checkpoint
    if serial:
        env.update({"RICL_MAX_BATCH": "1", "RICL_INFERENCE_WORKERS": "1"})
    return server_process(env)


def teach(url: str, demos: int, steps: int) -> None:
    rest = RestClient(url, timeout_s=600)
    if rest.find_task("soak") is None:
        rest.put_task("soak", "pick up the cube")
        rest.upload_demos("soak", [synthetic_demo(steps, seed) for seed in range(demos)])


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    times, latency = zip(*result["timeline"], strict=True) if result["timeline"] else ([], [])
    top.scatter(times, latency, s=3, alpha=0.5)
    top.set_ylabel("round trip (ms)")
    top.set_title(
        f"{result['robots']} robots at {result['hz']} Hz: p50 {result['p50_ms']:.0f} ms,"
        f" p99 {result['p99_ms']:.0f} ms, {result['errors']} errors"
    )
    mem_t, mem = zip(*result["memory_mb"], strict=True)
    bottom.plot(mem_t, mem)
    bottom.set_ylabel("server RSS (MB)")
    bottom.set_xlabel("seconds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def summary(result: dict) -> str:
    memory = [m for _, m in result["memory_mb"]]
    return (
        f"{result['robots']} robots @ {result['hz'] or 'max'} Hz for {result['seconds']:.0f}"
        f" s: {result['queries']} queries, {result['throughput_qps']:.1f} q/s, "
        f"p50 {result['p50_ms']:.1f} ms, p99 {result['p99_ms']:.1f} ms, "
        f"mean batch {result['mean_batch']:.2f}, errors {result['errors']}, "
        f"RSS {memory[0]:.0f} -> {memory[-1]:.0f} MB (max {max(memory):.0f})"
    )


def parse_server_args(parser: argparse.ArgumentParser) -> argparse.Namespace:
    """The server and teaching options every soak shares; makes the output folder."""
    parser.add_argument("--policy", default="retrieve-and-play")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--demo-steps", type=int, default=30)
    parser.add_argument("--out", type=Path, default=Path("docs/benchmarks"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--hz", type=float, default=5.0)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument(
        "--saturate", action="store_true", help="back-to-back queries, batched vs serial"
    )
    args = parse_server_args(parser)

    with tempfile.TemporaryDirectory() as data_dir:
        runs = [("batched", False), ("serial", True)] if args.saturate else [("paced", False)]
        results = {}
        for name, serial in runs:
            with start_server(data_dir, args, serial) as (url, process):
                teach(url, args.demos, args.demo_steps)
                hz = None if args.saturate else args.hz
                results[name] = run_load(url, process.pid, args.robots, hz, args.seconds)
            print(f"{name:8s} {summary(results[name])}")
    tag = f"{args.policy}-{args.robots}robots-{'saturate' if args.saturate else f'{args.hz:g}hz'}"
    if args.saturate:
        ratio = results["batched"]["throughput_qps"] / results["serial"]["throughput_qps"]
        print(f"batched / serial throughput: {ratio:.2f}x")
    else:
        plot(results["paced"], args.out / f"soak-{tag}.png")
    slim = {k: {key: v for key, v in r.items() if key != "timeline"} for k, r in results.items()}
    (args.out / f"soak-{tag}.json").write_text(json.dumps(slim, indent=1))
    print(f"wrote {args.out}/soak-{tag}.*")


if __name__ == "__main__":
    main()
