"""One optimiser step of the base network on synthetic inputs: with the front end learned
(pixels in) or frozen (its features given, ``--freeze-front-end``), training the chunk head
alone (the query is just BOS) or both heads (BOS + 40 action tokens). Median of the timed
steps after a warm-up, batch 64, float32; data loading is not included.

    .venv/bin/python benchmarks/bench_train_step.py [--threads 2] [--steps 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from model.model import Context, RiclConfig, RiclTransformer

BATCH = 64
WARM_UP = 2


def context(cfg: RiclConfig, tokens: int, frozen: bool) -> Context:
    size = cfg.image_size
    return Context(
        query_images=torch.randint(0, 255, (BATCH, cfg.cameras, size, size, 3), dtype=torch.uint8),
        neighbour_features=torch.zeros(BATCH, 0, cfg.cameras, cfg.feature_dim),
        prompts=torch.randn(BATCH, 1, cfg.prompt_dim),
        states=torch.randn(BATCH, 1, cfg.state_dim),
        neighbour_chunks=torch.zeros(BATCH, 0, cfg.horizon, cfg.action_dim),
        query_actions=torch.randint(0, cfg.action_vocab, (BATCH, tokens)),
        query_features=torch.randn(BATCH, cfg.cameras, cfg.feature_dim) if frozen else None,
    )


def step_seconds(tokens: int, frozen: bool, steps: int) -> float:
    torch.manual_seed(0)
    cfg = RiclConfig(num_neighbours=0, interpolation=False)
    model = RiclTransformer(cfg)
    model.front_end.requires_grad_(not frozen)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    ctx = context(cfg, tokens, frozen)
    times = []
    for i in range(WARM_UP + steps):
        start = time.perf_counter()
        logits, chunk = model(ctx)
        (logits.mean() + chunk.mean()).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if i >= WARM_UP:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=7, help="timed steps per case")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"batch {BATCH}, float32, {args.threads} threads; median s per step")
    for heads, tokens in (("chunk head alone", 1), ("both heads", 40)):
        learned = step_seconds(tokens, frozen=False, steps=args.steps)
        frozen = step_seconds(tokens, frozen=True, steps=args.steps)
        print(f"{heads:<17} front end learned {learned:.3f} s, frozen {frozen:.3f} s "
              f"({learned / frozen:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
