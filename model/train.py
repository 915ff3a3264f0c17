"""Training: ``prime`` (RICL on many tasks) and ``finetune`` (the same objective on one task).

    python -m model.train prime --demos DIR --out checkpoints/ricl        [--base]
    python -m model.train finetune --task-demos DIR/<task> --from CKPT --out CKPT_FT
    python -m model.train calibrate CKPT --demos DIR      [--queries 320]

Every step of every demo is a query; its neighbours are the nearest steps of the
other demos of its task. ``--base`` trains the base VLA: the same network with no
retrieved groups and no interpolation. Deterministic for a seed; ``--resume``
continues from the last periodic checkpoint (weights in OUT, optimiser and step
in OUT.train/state.pt) and reproduces an uninterrupted run.

``calibrate`` sets the lambda a checkpoint's interpolation layer serves with: the one
of a grid with the lowest teacher-forced NLL on the demos given (the training objective
on steps used as queries, each with its neighbours from the task's other demos). With
d_max the *largest* nearest-neighbour distance in priming, the paper's lambda = 10 gives
a typical query w ~ 0.002: the layer hardly acts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.batch import Batch, collate
from model.checkpoint import Checkpoint, CheckpointMeta, load_checkpoint, save_checkpoint
from model.data import load_demos, step_chunks, training_neighbours
from model.dataset import TrainingSet
from model.fast import FastTokenizer
from model.interpolation import interpolated_nll, interpolation_weight_torch, plain_nll
from model.model import RiclConfig, RiclTransformer
from model.normalize import NormStats, QuantileStats
from model.text import WordVocabulary, prompt_encoder_id, prompt_inputs
from retrieval_store.encoder import ImageEncoder

DEFAULT_CACHE_DIR = Path(".cache/ricl-features")
HORIZON = 15


@dataclass
class TrainConfig:
    epochs: float = 3.0
    batch_size: int = 16
    lr: float = 3e-4
    min_lr_fraction: float = 0.1
    warmup_steps: int = 300
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every: int = 500  # optimiser steps
    max_steps: int | None = None  # stop after this many steps; the schedule is unchanged


def compute_loss(model: RiclTransformer, batch: Batch, d_max: float) -> torch.Tensor:
    """Loss on the query's action tokens only; interpolated when the model has the layer."""
    cfg = model.config
    logits = model(batch.context)
    if cfg.interpolation and cfg.num_neighbours:
        weight = interpolation_weight_torch(batch.distance, d_max, cfg.interpolation_lambda)
        return interpolated_nll(logits, batch.targets, batch.copy_tokens, weight, batch.ignore)
    return plain_nll(logits, batch.targets, batch.ignore)


def learning_rate(step: int, total: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    cosine = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return cfg.lr * (cfg.min_lr_fraction + (1 - cfg.min_lr_fraction) * cosine)


def batch_rows(num_rows: int, batch_size: int, seed: int, start_step: int) -> Iterator[np.ndarray]:
    """Row indices of every batch from ``start_step`` on: a fresh permutation per epoch."""
    per_epoch = max(1, num_rows // batch_size)
    step = start_step
    while True:
        epoch, position = divmod(step, per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(num_rows)
        yield order[position * batch_size : (position + 1) * batch_size]
        step += 1


def state_dir(out: Path) -> Path:
    return out.with_name(out.name + ".train")


def train(
    ckpt: Checkpoint,
    data: TrainingSet,
    out: Path,
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
) -> Checkpoint:
    """Optimise ``ckpt.model`` on ``data``; save to ``out`` periodically and at the end."""
    model = ckpt.model
    torch.manual_seed(cfg.seed)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95)
    )
    steps_per_epoch = max(1, len(data) // cfg.batch_size)
    total = math.ceil(cfg.epochs * steps_per_epoch)  # the schedule's length
    stop = total if cfg.max_steps is None else min(total, cfg.max_steps)
    start = 0
    state_file = state_dir(out) / "state.pt"
    if resume and state_file.is_file():
        state = torch.load(state_file, weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        start = int(state["step"])
    model.train()
    rows = batch_rows(len(data), cfg.batch_size, cfg.seed, start)
    losses: list[float] = []
    began = time.perf_counter()
    bar = tqdm(
        range(start, stop),
        desc="train",
        unit="step",
        disable=not progress,
        initial=start,
        total=stop,
    )
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, total, cfg)
        batch = collate([data.sample(int(r)) for r in next(rows)], model.config, training=True)
        loss = compute_loss(model, batch, ckpt.meta.d_max)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        losses.append(loss.item())
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
        done = step + 1
        if done % cfg.checkpoint_every == 0 or done == stop:
            elapsed = time.perf_counter() - began
            ckpt.meta.training.update(
                step=done,
                total_steps=total,
                loss_last_50=float(np.mean(losses[-50:])),
                steps_per_s=(done - start) / max(elapsed, 1e-9),
                train_config=dataclasses.asdict(cfg),
            )
            _save(ckpt, optimizer, out, done)
    model.eval()
    return ckpt


def _save(ckpt: Checkpoint, optimizer: torch.optim.Optimizer, out: Path, step: int) -> None:
    was_training = ckpt.model.training
    save_checkpoint(out, ckpt)
    state_dir(out).mkdir(parents=True, exist_ok=True)
    temporary = state_dir(out) / "state.pt.tmp"
    torch.save({"optimizer": optimizer.state_dict(), "step": step}, temporary)
    temporary.replace(state_dir(out) / "state.pt")
    ckpt.model.train(was_training)


# --- prime -------------------------------------------------------------------------


def prime(
    demos_dir: str | Path,
    out: str | Path,
    encoder: ImageEncoder,
    encoder_spec: str,
    model_config: RiclConfig,
    train_config: TrainConfig,
    *,
    fast_scale: float = 10.0,
    fast_vocab: int = 1024,
    horizon: int = HORIZON,
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
    resume: bool = False,
    progress: bool = True,
) -> Checkpoint:
    """Fit normalisation and FAST on the priming demos, then train from scratch (or resume)."""
    out = Path(out)
    demos = load_demos(demos_dir, encoder, cache_dir)
    if resume and (out / "config.json").is_file():
        ckpt = load_checkpoint(out)  # same tokenizer, stats and d_max as the interrupted run
    else:
        ckpt = _new_checkpoint(
            demos,
            encoder,
            encoder_spec,
            model_config,
            fast_scale,
            fast_vocab,
            horizon,
            train_config.seed,
        )
        shutil.rmtree(state_dir(out), ignore_errors=True)
    data = training_set(demos, ckpt)
    if not resume:
        _record_data(ckpt, data, demos_dir, "prime")
    return train(ckpt, data, out, train_config, resume=resume, progress=progress)


def _new_checkpoint(
    demos: list,
    encoder: ImageEncoder,
    encoder_spec: str,
    config: RiclConfig,
    fast_scale: float,
    fast_vocab: int,
    horizon: int,
    seed: int,
) -> Checkpoint:
    norm = NormStats(
        QuantileStats.fit(np.concatenate([d.state for d in demos])),
        QuantileStats.fit(np.concatenate([d.actions for d in demos])),
    )
    chunks = norm.actions.normalize(np.concatenate(step_chunks(demos, horizon)))
    tokenizer = FastTokenizer.fit(chunks, scale=fast_scale, vocab_size=fast_vocab)
    longest = max(len(tokenizer.encode(c)) for c in chunks)
    words = (
        WordVocabulary.fit(sorted({d.prompt for d in demos}))
        if config.prompt_encoder == "learned"
        else None
    )
    config = dataclasses.replace(
        config,
        action_vocab=tokenizer.vocab_size,
        max_action_tokens=longest + 1 + max(4, longest // 4),  # room for new tasks' chunks
        image_tokens=encoder.tokens_per_image,
        image_token_dim=encoder.token_dim,
        prompt_vocab=len(words) if words else 0,
    )
    d_max = float(training_neighbours(demos, 1).distance[:, 0].max())
    if d_max <= 0:
        raise ValueError(
            "every query's nearest neighbour is at distance 0: are the demos "
            "duplicates of each other?"
        )
    torch.manual_seed(seed)
    meta = CheckpointMeta(
        d_max=d_max,
        encoder_id=encoder.encoder_id,
        encoder_spec=encoder_spec,
        image_size=encoder.image_size,
        horizon=horizon,
        prompt_encoder_id=prompt_encoder_id(config.prompt_encoder),
    )
    return Checkpoint(RiclTransformer(config), meta, norm, tokenizer, words)


def training_set(demos: list, ckpt: Checkpoint) -> TrainingSet:
    k = ckpt.config.num_neighbours
    neighbours = training_neighbours(demos, k) if k else None
    prompts = sorted({d.prompt for d in demos})
    inputs = prompt_inputs(prompts, ckpt.config.prompt_encoder, ckpt.words)
    return TrainingSet(
        demos,
        neighbours,
        k,
        ckpt.norm,
        ckpt.tokenizer,
        dict(zip(prompts, inputs, strict=True)),
        eos_id=ckpt.config.eos_id,
    )


def _record_data(ckpt: Checkpoint, data: TrainingSet, demos_dir: str | Path, stage: str) -> None:
    lengths = data.token_lengths()
    too_long = int((lengths > ckpt.config.max_action_tokens - 1).sum())
    if too_long:
        print(
            f"warning: {too_long} of {len(lengths)} action chunks have more than "
            f"{ckpt.config.max_action_tokens - 1} FAST tokens and are truncated"
        )
    ckpt.meta.training.setdefault("stages", []).append(
        {
            "stage": stage,
            "demos_dir": str(demos_dir),
            "demos": len(data.demos),
            "tasks": len({d.task_id for d in data.demos}),
            "queries": len(data),
            "mean_action_tokens": float(lengths.mean()),
            "max_action_tokens": int(lengths.max()),
            "truncated_chunks": too_long,
        }
    )


# --- finetune ----------------------------------------------------------------------


def finetune(
    task_demos: str | Path,
    from_checkpoint: str | Path,
    out: str | Path,
    encoder: ImageEncoder,
    train_config: TrainConfig,
    *,
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
    resume: bool = False,
    progress: bool = True,
) -> Checkpoint:
    """Continue training a primed checkpoint on one task's demos, same objective and d_max."""
    out = Path(out)
    source = out if resume and (out / "config.json").is_file() else Path(from_checkpoint)
    ckpt = load_checkpoint(source)
    if encoder.encoder_id != ckpt.meta.encoder_id:
        raise ValueError(
            f"the checkpoint was trained on {ckpt.meta.encoder_id} features, "
            f"the encoder given is {encoder.encoder_id}"
        )
    if source != out:
        shutil.rmtree(state_dir(out), ignore_errors=True)
    demos = load_demos(task_demos, encoder, cache_dir)
    data = training_set(demos, ckpt)
    if source != out:
        _record_data(ckpt, data, task_demos, "finetune")
    return train(ckpt, data, out, train_config, resume=resume, progress=progress)


# --- calibrate ---------------------------------------------------------------------

LAMBDA_GRID = (20.0, 10.0, 7.0, 5.0, 3.0, 2.0, 1.0, 0.5)


@torch.no_grad()
def nll_by_lambda(
    ckpt: Checkpoint, data: TrainingSet, rows: np.ndarray, lambdas: tuple[float, ...]
) -> dict[float, float]:
    """Teacher-forced NLL per action token of the interpolated output, for each lambda."""
    model, sums, tokens = ckpt.model.eval(), dict.fromkeys(lambdas, 0.0), 0
    for start in range(0, len(rows), 16):
        batch = collate([data.sample(int(r)) for r in rows[start : start + 16]], ckpt.config, True)
        logits, counted = model(batch.context), int((~batch.ignore).sum())
        for lam in lambdas:
            w = interpolation_weight_torch(batch.distance, ckpt.meta.d_max, lam)
            nll = interpolated_nll(logits, batch.targets, batch.copy_tokens, w, batch.ignore)
            sums[lam] += float(nll) * counted
        tokens += counted
    return {lam: total / max(tokens, 1) for lam, total in sums.items()}


def calibrate(
    checkpoint: str | Path,
    demos_dir: str | Path,
    encoder: ImageEncoder,
    *,
    queries: int = 320,
    lambdas: tuple[float, ...] = LAMBDA_GRID,
    seed: int = 0,
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
) -> Checkpoint:
    """Write into CHECKPOINT the lambda (of ``lambdas``) with the lowest teacher-forced NLL
    on a seeded sample of the steps of DEMOS as queries, and append the scores to its
    training record; the weights are untouched. One lambda given: set it."""
    ckpt = load_checkpoint(checkpoint)
    if not (ckpt.config.num_neighbours and ckpt.config.interpolation):
        raise ValueError(f"{checkpoint} has no interpolation layer to calibrate")
    data = training_set(load_demos(demos_dir, encoder, cache_dir), ckpt)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(data), size=min(len(data), queries), replace=False)
    scores = nll_by_lambda(ckpt, data, rows, lambdas)
    ckpt.meta.serve_lambda = min(scores, key=scores.__getitem__)
    ckpt.meta.training.setdefault("calibrations", []).append(
        {
            "demos_dir": str(demos_dir),
            "queries": len(rows),
            "nll_per_token_by_lambda": {str(k): v for k, v in scores.items()},
            "serve_lambda": ckpt.meta.serve_lambda,
        }
    )
    save_checkpoint(checkpoint, ckpt)
    return ckpt


# --- command line ------------------------------------------------------------------


def _add_train_args(p: argparse.ArgumentParser, epochs: float, lr: float, warmup: int) -> None:
    p.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    p.add_argument("--epochs", type=float, default=epochs)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--warmup", type=int, default=warmup)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=DEFAULT_CACHE_DIR,
        help="image-feature cache (keyed by encoder id + demo file hash)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT's last checkpoint")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _train_config(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
    )


def parse_shard(text: str) -> tuple[int, int]:
    index, sep, count = text.partition("/")
    try:
        shard = int(index), int(count)
    except ValueError:
        shard = (-1, 0)
    if not sep or not 0 <= shard[0] < shard[1]:
        raise argparse.ArgumentTypeError(f"--shard takes I/N with 0 <= I < N, got {text!r}")
    return shard


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m model.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prime", help="train a RICL-VLA (or --base VLA) on priming demos")
    p.add_argument("--demos", required=True, type=Path, help="DIR/<task_id>/demo_*.npz")
    p.add_argument("--base", action="store_true", help="the base VLA: no retrieved groups")
    p.add_argument("--no-interpolation", action="store_true", help="ablate the layer")
    p.add_argument("--encoder", default="efficientnet-lite0", help="model.encoders spec")
    p.add_argument("--prompt-encoder", choices=["minilm", "learned"], default="minilm")
    p.add_argument("--num-neighbours", type=int, default=4)
    p.add_argument("--d-model", type=int, default=RiclConfig.d_model)
    p.add_argument("--n-layers", type=int, default=RiclConfig.n_layers)
    p.add_argument("--n-heads", type=int, default=RiclConfig.n_heads)
    p.add_argument("--fast-scale", type=float, default=10.0)
    p.add_argument("--fast-vocab", type=int, default=1024)
    _add_train_args(p, epochs=1.0, lr=3e-4, warmup=300)  # ~50 min for 400 demos here
    f = sub.add_parser("finetune", help="finetune a checkpoint on one task's demos")
    f.add_argument("--task-demos", required=True, type=Path, help="DIR with task.json + demos")
    f.add_argument("--from", dest="from_checkpoint", required=True, type=Path)
    _add_train_args(f, epochs=10.0, lr=1e-4, warmup=50)
    c = sub.add_parser("features", help="fill the image-feature cache (no training)")
    c.add_argument("--demos", required=True, type=Path, help="DIR/<task_id>/demo_*.npz")
    c.add_argument("--encoder", default="efficientnet-lite0", help="model.encoders spec")
    c.add_argument("--shard", type=parse_shard, default=(0, 1), help="I/N: every N-th demo from I")
    c.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    c.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    k = sub.add_parser("calibrate", help="set the interpolation layer's serving lambda")
    k.add_argument("checkpoint", type=Path)
    k.add_argument("--demos", required=True, type=Path, help="DIR/<task_id>/demo_*.npz")
    k.add_argument("--queries", type=int, default=320, help="steps sampled as queries")
    k.add_argument("--lambdas", type=float, nargs="+", default=list(LAMBDA_GRID))
    k.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    k.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from model.encoders import make_encoder

    if args.command == "calibrate":
        spec = json.loads((args.checkpoint / "config.json").read_text())["encoder_spec"]
        ckpt = calibrate(
            args.checkpoint,
            args.demos,
            make_encoder(spec),
            queries=args.queries,
            lambdas=tuple(args.lambdas),
            cache_dir=args.cache_dir,
        )
        print(json.dumps(ckpt.meta.training["calibrations"][-1], indent=2))
        return
    if args.command == "features":
        demos = load_demos(args.demos, make_encoder(args.encoder), args.cache_dir, args.shard)
        print(json.dumps({"demos": len(demos), "steps": sum(d.length for d in demos)}))
        return
    if args.command == "prime":
        config = RiclConfig(
            num_neighbours=0 if args.base else args.num_neighbours,
            interpolation=not (args.base or args.no_interpolation),
            prompt_encoder=args.prompt_encoder,
            d_model=args.d_model,
            n_layers=args.n_layers,
            n_heads=args.n_heads,
        )
        encoder = make_encoder(args.encoder)
        ckpt = prime(
            args.demos,
            args.out,
            encoder,
            args.encoder,
            config,
            _train_config(args),
            fast_scale=args.fast_scale,
            fast_vocab=args.fast_vocab,
            cache_dir=args.cache_dir,
            resume=args.resume,
        )
    else:
        spec = json.loads((args.from_checkpoint / "config.json").read_text())["encoder_spec"]
        ckpt = finetune(
            args.task_demos,
            args.from_checkpoint,
            args.out,
            make_encoder(spec),
            _train_config(args),
            cache_dir=args.cache_dir,
            resume=args.resume,
        )
    print(
        json.dumps(
            {
                "checkpoint": str(args.out),
                "parameters": ckpt.model.num_parameters(),
                **{k: ckpt.meta.training.get(k) for k in ("step", "loss_last_50", "steps_per_s")},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
