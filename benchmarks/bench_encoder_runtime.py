"""The retrieval encoder per query: torch eager vs ONNX Runtime, interleaved in one run.

    python benchmarks/bench_encoder_runtime.py [--size 160] [--images 3] [--threads 1 2]
        [--repeats 200] [--out docs/benchmarks/encoder-runtime.json]

EfficientNet-Lite0 as the server builds it (`make_encoder(spec, runtime=...)`), one
query's images (three cameras) per call, for each thread count; the runtimes alternate
call by call so machine load hits them alike. Prints medians and p90 per runtime, the
ratio, and the largest feature difference between them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from model.encoders import make_encoder

RUNTIMES = ("torch", "onnxruntime")


def measure(encoders: dict, images: np.ndarray, repeats: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in encoders}
    for _ in range(repeats):
        for name, encoder in encoders.items():
            start = time.perf_counter()
            encoder.encode(images)
            times[name].append(1e3 * (time.perf_counter() - start))
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--size", type=int, default=160, help="the encoder's input side (served: 160)")
    p.add_argument("--images", type=int, default=3, help="images per call (one query)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (args.images, args.size, args.size, 3), dtype=np.uint8)
    report: dict = {"size": args.size, "images": args.images, "repeats": args.repeats, "runs": []}
    for threads in args.threads:
        torch.set_num_threads(threads)  # the ONNX session takes the same count
        spec = f"efficientnet-lite0@{args.size}"
        encoders = {name: make_encoder(spec, runtime=name) for name in RUNTIMES}
        outputs = {name: e.encode(images) for name, e in encoders.items()}  # also warms up
        diff = float(np.abs(outputs["torch"] - outputs["onnxruntime"]).max())
        times = measure(encoders, images, args.repeats)
        run = {"threads": threads, "max_abs_diff": diff}
        for name in RUNTIMES:
            run[name] = {"p50_ms": float(np.median(times[name])),
                         "p90_ms": float(np.percentile(times[name], 90))}  # fmt: skip
        run["speedup"] = run["torch"]["p50_ms"] / run["onnxruntime"]["p50_ms"]
        report["runs"].append(run)
        print(f"{threads} thread(s): torch p50 {run['torch']['p50_ms']:.1f} ms, onnxruntime "
              f"p50 {run['onnxruntime']['p50_ms']:.1f} ms ({run['speedup']:.2f}x); "
              f"max |diff| {diff:.1e}")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
