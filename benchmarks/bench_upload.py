"""Teaching a task: wall time to upload and index a task's demos, acknowledged once durable.

    python -m benchmarks.bench_upload --demos DIR/<task> [--count 20] \
        [--runtimes onnxruntime torch] [--out docs/benchmarks/upload.json]

For each encoder runtime a real server (`python -m server`'s app on loopback, the shipped
default checkpoint, a fresh data dir) is started; the demos are uploaded through the REST
client one at a time, alternating between the servers demo by demo so machine load hits
both alike. Each upload returns only once the demo is embedded, written and fsynced. Prints
per runtime the total for COUNT demos, the median per demo and steps per second.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.live_server import running_server
from client.demos import demo_paths, load_demo
from client.rest import RestClient
from server.settings import Settings

TASK = "bench-upload"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--demos", type=Path, required=True, help="a task folder of demo_*.npz")
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--runtimes", nargs="+", default=["onnxruntime", "torch"])
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    paths = demo_paths(args.demos)[: args.count]
    if len(paths) < args.count:
        raise SystemExit(f"{args.demos} has {len(paths)} demos, {args.count} asked for")
    steps = [len(load_demo(path)["actions"]) for path in paths]
    seconds: dict[str, list[float]] = {r: [] for r in args.runtimes}
    with contextlib.ExitStack() as stack:
        clients = {}
        for runtime in args.runtimes:
            data = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            settings = Settings(data_dir=data, encoder_runtime=runtime, grpc_port=0)
            url = stack.enter_context(running_server(settings, startup_timeout_s=300))
            clients[runtime] = stack.enter_context(RestClient(url, timeout_s=300))
            clients[runtime].put_task(TASK, "benchmark task")
        for path in paths:
            for runtime, rest in clients.items():
                start = time.perf_counter()
                rest.upload_demos(TASK, [path], progress=False)
                seconds[runtime].append(time.perf_counter() - start)
    report = {"demos": len(paths), "steps": int(sum(steps)), "runtimes": {}}
    for runtime, times in seconds.items():
        total = float(sum(times))
        report["runtimes"][runtime] = {
            "total_s": total,
            "median_s_per_demo": float(np.median(times)),
            "steps_per_s": sum(steps) / total,
        }
        print(f"{runtime}: {len(paths)} demos ({sum(steps)} steps) in {total:.1f} s, median "
              f"{np.median(times):.2f} s per demo, {sum(steps) / total:.0f} steps/s")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
