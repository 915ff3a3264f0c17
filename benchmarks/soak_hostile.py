"""Soak with one hostile robot: N-1 well-behaved robots (benchmarks/soak.py's) and one that
sends bad frames at the same rate, against one server process. Pass: zero errors for the
well-behaved robots (issue 16: one robot's bad query must never fail its batchmates).

    nice -n 19 .venv/bin/python benchmarks/soak_hostile.py --robots 8 --hz 5 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable

import msgpack
import numpy as np
from soak import (
    RobotLog,
    load_stats,
    parse_server_args,
    robot,
    sample_memory,
    start_server,
    summary,
    teach,
)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from client import schema
from client.wire import packb


def _obs(**override: np.ndarray) -> dict:
    image = np.full((224, 224, 3), 120, np.uint8)
    obs = {key: image for key in schema.IMAGE_KEYS}
    obs[schema.STATE] = np.zeros(8, np.float32)
    obs.update(override)
    return obs


def _ndarray(shape: list[int], dtype: str, data: bytes = b"x") -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


HOSTILE: dict[str, Callable[[], bytes | str]] = {
    "thin top image 8x2048": lambda: packb(
        _obs(**{schema.TOP_IMAGE: np.full((8, 2048, 3), 9, np.uint8)})
    ),
    "thin side image 2048x8": lambda: packb(
        _obs(**{schema.SIDE_IMAGE: np.full((2048, 8, 3), 9, np.uint8)})
    ),
    "float64 image": lambda: packb(_obs(**{schema.TOP_IMAGE: np.zeros((224, 224, 3))})),
    "NaN state": lambda: packb(_obs(**{schema.STATE: np.full(8, np.nan, np.float32)})),
    "state shape (3,)": lambda: packb(_obs(**{schema.STATE: np.zeros(3, np.float32)})),
    "garbage bytes": lambda: b"\xc1\xc1\xc1\xff\x00",
    "msgpack list": lambda: msgpack.packb([1, 2, 3]),
    "object dtype": lambda: msgpack.packb({schema.TOP_IMAGE: _ndarray([1], "|O")}),
    "huge declared shape": lambda: msgpack.packb(
        {schema.TOP_IMAGE: _ndarray([10**9, 10**9, 3], "|u1")}
    ),
    "text frame": lambda: "hello",
}


def hostile_robot(url: str, hz: float, stop_at: float, replies: Counter) -> None:
    """Cycles through HOSTILE; counts the server's answers (text = a refusal, bytes = served)."""
    ws_url = url.replace("http://", "ws://") + "/infer?task=soak"
    frames = list(HOSTILE.items())
    step = 0
    while time.perf_counter() < stop_at:
        try:
            with connect(ws_url, max_size=None, open_timeout=30) as ws:
                ws.recv(timeout=30)  # metadata
                tick = time.perf_counter()
                while time.perf_counter() < stop_at:
                    name, make = frames[step % len(frames)]
                    step += 1
                    ws.send(make())
                    answer = ws.recv(timeout=30)
                    replies[f"{name}: {'text' if isinstance(answer, str) else 'actions'}"] += 1
                    tick += 1.0 / hz
                    time.sleep(max(0.0, tick - time.perf_counter()))
        except (ConnectionClosed, TimeoutError, OSError) as exc:
            replies[f"connection lost ({type(exc).__name__})"] += 1


def run(url: str, pid: int, robots: int, hz: float, seconds: float) -> dict:
    logs = [RobotLog() for _ in range(robots - 1)]
    replies: Counter = Counter()
    start = time.perf_counter()
    stop_at = start + seconds
    threads = [
        threading.Thread(target=robot, args=(url, i, hz, start, stop_at, logs[i]))
        for i in range(robots - 1)
    ]
    threads.append(threading.Thread(target=hostile_robot, args=(url, hz, stop_at, replies)))
    for thread in threads:
        thread.start()
    memory = sample_memory(pid, threads, start)
    return {
        "robots": robots - 1,
        "hostile_robots": 1,
        "hz": hz,
        "seconds": seconds,
        **load_stats(logs, seconds),
        "hostile_frames": sum(replies.values()),
        "hostile_replies": dict(sorted(replies.items())),
        "memory_mb": memory,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=8, help="in all, one of them hostile")
    parser.add_argument("--hz", type=float, default=5.0)
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parse_server_args(parser)
    with (
        tempfile.TemporaryDirectory() as data_dir,
        start_server(data_dir, args, serial=False) as (url, process),
    ):
        teach(url, args.demos, args.demo_steps)
        result = run(url, process.pid, args.robots, args.hz, args.seconds)
    print(f"well-behaved {summary(result)}")
    print(f"hostile robot: {result['hostile_frames']} frames; {result['hostile_replies']}")
    verdict = "PASS" if result["errors"] == 0 and result["queries"] > 0 else "FAIL"
    print(f"{verdict}: {result['errors']} errors for the {args.robots - 1} well-behaved robots")
    tag = f"{args.policy}-{args.robots}robots-{args.hz:g}hz"
    (args.out / f"soak-hostile-{tag}.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}/soak-hostile-{tag}.json")


if __name__ == "__main__":
    main()
