"""Image-encoder cost per image at several input sizes, measured side by side.

    python benchmarks/bench_encoder_sizes.py [--sizes 224 160] [--batch 24] [--repeats 5]

EfficientNet-Lite0 on one torch thread (the server's default per worker), random
uint8 images already at the encoder's size; sizes are interleaved in every repeat so
machine load hits them alike. Prints the median ms per image and the ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from model.encoders import make_encoder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[224, 160])
    p.add_argument("--batch", type=int, default=24)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    encoders = {s: make_encoder(f"efficientnet-lite0@{s}") for s in args.sizes}
    images = {s: rng.integers(0, 255, (args.batch, s, s, 3), dtype=np.uint8) for s in args.sizes}
    for s, encoder in encoders.items():
        encoder.encode(images[s][:4])  # warm-up
    per_image: dict[int, list[float]] = {s: [] for s in args.sizes}
    for _ in range(args.repeats):
        for s, encoder in encoders.items():
            start = time.perf_counter()
            encoder.encode(images[s])
            per_image[s].append(1e3 * (time.perf_counter() - start) / args.batch)
    first = args.sizes[0]
    for s in args.sizes:
        median = float(np.median(per_image[s]))
        ratio = median / float(np.median(per_image[first]))
        label = f"{s}x{s}: {median:.1f} ms per image (median of {args.repeats})"
        print(f"{label}, {ratio:.2f}x the {first}x{first} cost")


if __name__ == "__main__":
    main()
