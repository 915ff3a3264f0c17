"""Training: ``prime`` (RICL on many tasks) and ``finetune`` (the same objective on one task).

    python -m model.train prime --demos DIR [DIR ...] --out CKPT  [--base] [--init-from BASE]
    python -m model.train finetune --task-demos DIR/<task> --from CKPT --out CKPT_FT
    python -m model.train features --demos DIR          # fill the caches only
    python -m model.train calibrate CKPT --demos DIR    # the serving lambda, by error
    python -m model.train serve CKPT --head chunk --reason WHY   # serving defaults
    python -m model.train front-end --demos DIR --from CKPT --out CKPT_FE

This module is the library (prime, finetune, calibrate, pretrain_front_end, ...);
model/train_cli.py is the command line, its defaults TrainConfig's.

Every step of every demo is a query; its neighbours are the nearest steps of the
other demos of its task (model.data). ``--base`` trains the base VLA: the same
network with no retrieved groups and no interpolation. ``--init-from`` starts from
another checkpoint's weights where the shapes agree (RICL primes a pretrained VLA:
the base). The loss is the token head's (interpolated) NLL plus the chunk head's
L1, each weighted (``--heads`` trains one of them only). Deterministic for a seed;
``--resume`` continues from the last periodic checkpoint (weights in OUT, optimiser
and step in OUT.train/state.pt) and reproduces an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from client import schema
from model.batch import Batch
from model.checkpoint import (
    Checkpoint,
    CheckpointMeta,
    load_checkpoint,
    save_checkpoint,
)
from model.data import DemoRecord, load_demos, step_chunks, training_neighbours
from model.dataset import HAND_COLUMNS, Augment, TrainingSet
from model.fast import FastTokenizer
from model.interpolation import (
    interpolated_chunk,
    interpolated_nll,
    interpolation_weight_torch,
    plain_nll,
)
from model.model import RiclConfig, RiclTransformer
from model.normalize import NormStats, QuantileStats
from model.text import WordVocabulary, prompt_encoder_id, prompt_inputs
from model.vision import random_shift
from retrieval_store.encoder import ImageEncoder

DEFAULT_CACHE_DIR = Path(".cache/ricl-demos")
HORIZON = 15
HEADS = ("both", "tokens", "chunk")
AUX_SCALE = 10.0  # aux targets are metres; the loss reads them in decimetres
WRIST_CAMERA = schema.CAMERAS.index("wrist")
FRONT_END_LR = 1e-3  # the front end trained alone (python -m model.train front-end's default)


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 matmuls natively (AVX512-BF16 or AMX).

    Without them torch falls back to a generic bf16 GEMM: measured on an AMD EPYC (AVX2
    only) a training step took ~49 s under autocast against ~3 s in float32."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


@dataclass
class TrainConfig:
    epochs: float = 10.0
    batch_size: int = 64
    lr: float = 3e-4
    min_lr_fraction: float = 0.05
    warmup_steps: int = 300
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every: int = 500  # optimiser steps
    max_steps: int | None = None  # stop after this many steps; the schedule is unchanged
    heads: str = "both"  # which heads' losses to train: both, tokens, chunk
    token_loss_weight: float = 1.0
    chunk_loss_weight: float = 10.0
    aux_loss_weight: float = 1.0  # demos with privileged targets only (sim priming data)
    wrong_prompt: float = 0.0  # model.dataset.Augment
    unrelated_neighbours: float = 0.0
    state_dropout: float = 0.0
    cue_dropout: float = 0.0
    # False: retrieval picks no demo's steps after its last release, as a server with
    # RICL_INDEX_FINISHED_STEPS=false (the checkpoint's default then)
    index_finished: bool = True
    shift: bool = True
    refresh_every: int = 0  # steps between neighbour-feature refreshes; 0: once per epoch
    pool_size: int | None = 25  # training retrieval pools (demos per task and pool)
    bf16: bool = dataclasses.field(default_factory=native_bf16)  # autocast where it is native
    # prime: train the front end alone to locate the scene items for this many steps first
    front_end_steps: int = 0
    # the front end's weights fixed: every step's query features are computed once
    # (feature_views versions: one unshifted, the rest randomly shifted) and a step costs
    # the transformer alone
    freeze_front_end: bool = False
    feature_views: int = 4
    # the wrist camera's slot heads locate items relative to the hand (hand_relative)
    wrist_relative: bool = False


def compute_loss(
    model: RiclTransformer, batch: Batch, d_max: float, cfg: TrainConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """Token NLL (interpolated when the model has the layer) + weighted chunk L1."""
    mc = model.config
    if relative_head_only(model, cfg):
        return _relative_loss(model, batch, d_max, cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
        logits, chunk, aux, slots = model.forward_with_aux(batch.context)
    weight = layer_weight(model, batch, d_max)
    parts: dict[str, float] = {}
    loss = torch.zeros(())
    if cfg.heads in ("both", "tokens"):
        token_loss = (
            interpolated_nll(logits, batch.targets, batch.copy_tokens, weight, batch.ignore)
            if mc.interpolates
            else plain_nll(logits, batch.targets, batch.ignore)
        )
        loss = loss + cfg.token_loss_weight * token_loss
        parts["token_nll"] = float(token_loss.detach())
    if cfg.heads in ("both", "chunk"):
        chunk_loss = served_chunk_l1(model, chunk, batch, weight)
        loss = loss + cfg.chunk_loss_weight * chunk_loss
        parts["chunk_l1"] = float(chunk_loss.detach())
    if cfg.aux_loss_weight > 0 and batch.aux is not None and bool(batch.has_aux.any()):
        task_loss = masked_mse(aux, batch.aux[:, : mc.aux_dim])
        slots_loss = slot_loss(slots, batch.aux, mc.aux_dim, _hand_frame(cfg))
        loss = loss + cfg.aux_loss_weight * (task_loss + slots_loss)
        parts["aux_cm"] = rms_cm(task_loss)
        parts["slots_cm"] = rms_cm(slots_loss)
    return loss, parts


def relative_head_only(model: RiclTransformer, cfg: TrainConfig) -> bool:
    """Whether a step trains the relative chunk head alone: its chunk needs no pass of the
    transformer, so nothing else would get a gradient from the chunk loss."""
    return model.relative_head is not None and cfg.heads == "chunk"


def _relative_loss(
    model: RiclTransformer, batch: Batch, d_max: float, cfg: TrainConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """compute_loss for relative_head_only: the interpolated chunk's L1, as served."""
    ctx = batch.context
    chunk = model.relative_chunk_of(ctx)
    chunk_loss = served_chunk_l1(model, chunk, batch, layer_weight(model, batch, d_max))
    return cfg.chunk_loss_weight * chunk_loss, {"chunk_l1": float(chunk_loss.detach())}


def layer_weight(model: RiclTransformer, batch: Batch, d_max: float) -> torch.Tensor:
    """(B,) the interpolation layer's weight on the nearest neighbour; 0 without the layer."""
    mc = model.config
    if not mc.interpolates:
        return torch.zeros_like(batch.distance)
    return interpolation_weight_torch(batch.distance, d_max, mc.interpolation_lambda)


def served_chunk(
    model: RiclTransformer, chunk: torch.Tensor, batch: Batch, weight: torch.Tensor
) -> torch.Tensor:
    """The chunk as served: the network's, mixed with the nearest neighbour's by ``weight``."""
    nearest = batch.context.neighbour_chunks[:, 0] if model.config.num_neighbours else 0.0
    return interpolated_chunk(chunk, nearest, weight)


def served_chunk_l1(
    model: RiclTransformer, chunk: torch.Tensor, batch: Batch, weight: torch.Tensor
) -> torch.Tensor:
    """L1 to the target of the chunk as served."""
    return (served_chunk(model, chunk, batch, weight) - batch.target_chunks).abs().mean()


def slot_loss(
    slots: torch.Tensor, aux: torch.Tensor, task_dims: int, hand_frame: tuple[int, ...] = ()
) -> torch.Tensor:
    """masked_mse of every camera's (B, cameras, slots, 3) item positions against the aux
    labels' slot columns (those after the task's ``task_dims``). The cameras in
    ``hand_frame`` (a wrist camera) are asked instead for each item relative to the TCP,
    in the hand's yaw frame: what a camera that moves with the hand can see (labels
    without the hand columns give no such targets)."""
    batch, cameras, count = slots.shape[:3]
    items = aux[:, task_dims : task_dims + 3 * count].reshape(batch, 1, count, 3)
    targets = items.expand(batch, cameras, count, 3)
    if hand_frame:
        targets = targets.clone()
        relative = hand_relative(items[:, 0], aux, task_dims + 3 * count)
        for camera in hand_frame:
            targets[:, camera] = relative
    return masked_mse(slots, targets)


def hand_relative(items: torch.Tensor, aux: torch.Tensor, hand_column: int) -> torch.Tensor:
    """(B, slots, 3) world positions -> relative to the TCP, rotated by minus the hand's yaw
    (aux columns hand_column.. : TCP x, y, z, yaw; NaN where a label file lacks them)."""
    if aux.shape[1] < hand_column + HAND_COLUMNS:
        return torch.full_like(items, float("nan"))
    tcp = aux[:, hand_column : hand_column + 3]
    yaw = aux[:, hand_column + 3]
    offset = items - tcp[:, None]
    cos, sin = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    x, y = offset[..., 0], offset[..., 1]
    return torch.stack([cos * x + sin * y, -sin * x + cos * y, offset[..., 2]], dim=-1)


def _hand_frame(cfg: TrainConfig) -> tuple[int, ...]:
    return (WRIST_CAMERA,) if cfg.wrist_relative else ()


def rms_cm(mse: torch.Tensor) -> float:
    """A masked_mse (decimetres squared) as an RMS error in centimetres."""
    return float(100 * mse.detach().sqrt() / AUX_SCALE)


def masked_mse(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error in decimetres over the target's finite entries (NaN: no label)."""
    known = torch.isfinite(target)
    error = AUX_SCALE * (predicted - torch.nan_to_num(target))
    return (error.square() * known).sum() / known.sum().clamp(min=1)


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


def _refresh_every(steps_per_epoch: int, cfg: TrainConfig) -> int:
    return cfg.refresh_every or steps_per_epoch


def train(
    ckpt: Checkpoint,
    data: TrainingSet,
    out: Path,
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    cache_dir: str | Path | None = None,
) -> Checkpoint:
    """Optimise ``ckpt.model`` on ``data``; save to ``out`` periodically and at the end.
    ``cache_dir``: where a frozen front end's query features are kept between runs."""
    model = ckpt.model
    torch.manual_seed(cfg.seed)
    if cfg.freeze_front_end:
        model.front_end.requires_grad_(False)
        model.slot_heads.requires_grad_(False)  # they read the front end's features alone
        views = cfg.feature_views if cfg.shift else 1  # unshifted only: no other is read
        data.cache_query_features(model, views, cfg.seed, progress, cache_dir)
        if model.config.num_neighbours:  # a fixed front end: the neighbours' never change
            data.features = data.query_features[:, 0].copy()  # type: ignore[index]
    if relative_head_only(model, cfg):
        model.requires_grad_(False)
        model.relative_head.requires_grad_(True)  # type: ignore[union-attr]
    optimizer = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad],
        lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95),
    )  # fmt: skip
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
    augment = Augment(
        cfg.shift, cfg.wrong_prompt, cfg.unrelated_neighbours, cfg.state_dropout, cfg.cue_dropout
    )
    history: list[dict[str, float]] = []
    began = time.perf_counter()
    bar = tqdm(range(start, stop), desc="train", unit="step", disable=not progress,
               initial=start, total=stop)  # fmt: skip
    every = _refresh_every(steps_per_epoch, cfg)
    for step in bar:
        if (step % every == 0 or step == start) and not cfg.freeze_front_end:
            # a run resumed between two refreshes reads the features of the last one
            between = step == start and step % every != 0
            _neighbour_features(data, model, out, resumed=between, progress=progress)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, total, cfg)
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        batch = data.batch(next(rows), generator, augment, tokens=cfg.heads != "chunk")
        loss, parts = compute_loss(model, batch, ckpt.meta.d_max, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        history.append({"loss": float(loss.detach()), **parts})
        recent = {key: float(np.mean([h[key] for h in history[-50:]])) for key in history[-1]}
        bar.set_postfix({key: f"{value:.3f}" for key, value in recent.items()})
        done = step + 1
        if done % cfg.checkpoint_every == 0 or done == stop:
            elapsed = time.perf_counter() - began
            log = ckpt.meta.training.setdefault("log", [])
            log.append({"step": done, **recent})
            ckpt.meta.training.update(
                step=done,
                total_steps=total,
                last_50=recent,
                steps_per_s=(done - start) / max(elapsed, 1e-9),
                train_config=dataclasses.asdict(cfg),
            )
            _save(ckpt, optimizer, out, done)
    model.eval()
    return ckpt


def _neighbour_features(
    data: TrainingSet, model: RiclTransformer, out: Path, resumed: bool, progress: bool
) -> None:
    """Refresh the neighbours' features and keep them beside the optimiser state, so that a
    resumed run reads the features the uninterrupted one would (not the current network's)."""
    if not model.config.num_neighbours:
        return
    saved = state_dir(out) / "neighbour_features.npy"
    if resumed and saved.is_file():
        data.features = np.load(saved, allow_pickle=False)
        return
    data.refresh_features(model, progress)
    assert data.features is not None
    saved.parent.mkdir(parents=True, exist_ok=True)
    temporary = saved.with_suffix(".tmp.npy")
    np.save(temporary, data.features, allow_pickle=False)
    temporary.replace(saved)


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
    demos_dirs: list[Path],
    out: str | Path,
    encoder: ImageEncoder,
    encoder_spec: str,
    model_config: RiclConfig,
    train_config: TrainConfig,
    *,
    init_from: str | Path | None = None,
    fast_scale: float = 10.0,
    fast_vocab: int = 1024,
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
    resume: bool = False,
    progress: bool = True,
) -> Checkpoint:
    """Fit normalisation and FAST on the priming demos (or take them from ``init_from``),
    then train (or resume)."""
    out = Path(out)
    retrieves = model_config.num_neighbours > 0
    demos = load_demos(
        demos_dirs, encoder if retrieves else None, model_config.image_size, cache_dir
    )
    if resume and (out / "config.json").is_file():
        ckpt = load_checkpoint(out)  # same tokenizer, stats and d_max as the interrupted run
    else:
        source = load_checkpoint(init_from) if init_from else None
        ckpt = _new_checkpoint(
            demos, encoder, encoder_spec, model_config, fast_scale, fast_vocab, train_config,
            source,
        )  # fmt: skip
        shutil.rmtree(state_dir(out), ignore_errors=True)
    data = training_set(demos, ckpt, train_config)
    if train_config.front_end_steps and not _has_stage(ckpt, "front-end"):
        fe_config = dataclasses.replace(train_config, lr=FRONT_END_LR, warmup_steps=100)
        _front_end_stage(ckpt, data, train_config.front_end_steps, fe_config, progress, init_from)
        save_checkpoint(out, ckpt)  # a resumed run starts the policy from here
    if not _has_stage(ckpt, "prime"):
        _record_data(ckpt, data, demos_dirs, "prime", init_from)
    return train(
        ckpt, data, out, train_config, resume=resume, progress=progress, cache_dir=cache_dir
    )


def _has_stage(ckpt: Checkpoint, stage: str) -> bool:
    return any(s.get("stage") == stage for s in ckpt.meta.training.get("stages", []))


def _new_checkpoint(
    demos: list[DemoRecord],
    encoder: ImageEncoder,
    encoder_spec: str,
    config: RiclConfig,
    fast_scale: float,
    fast_vocab: int,
    train_config: TrainConfig,
    source: Checkpoint | None,
) -> Checkpoint:
    if source is not None:  # the same statistics and tokens as the network it starts from
        norm, tokenizer, words = source.norm, source.tokenizer, source.words
    else:
        norm = NormStats(
            QuantileStats.fit(np.concatenate([d.state for d in demos])),
            QuantileStats.fit(np.concatenate([d.actions for d in demos])),
        )
        chunks = norm.actions.normalize(np.concatenate(step_chunks(demos, HORIZON)))
        tokenizer = FastTokenizer.fit(chunks, scale=fast_scale, vocab_size=fast_vocab)
        words = (
            WordVocabulary.fit(sorted({d.prompt for d in demos}))
            if config.prompt_encoder == "learned"
            else None
        )
    chunks = norm.actions.normalize(np.concatenate(step_chunks(demos, HORIZON)))
    longest = max(len(tokenizer.encode(c)) for c in chunks)
    max_tokens = longest + 1 + max(4, longest // 4)  # room for new tasks' chunks
    if source is not None:
        max_tokens = source.config.max_action_tokens
    config = dataclasses.replace(
        config,
        action_vocab=tokenizer.vocab_size,
        max_action_tokens=max_tokens,
        horizon=HORIZON,
        prompt_vocab=len(words) if words else 0,
    )
    d_max = _d_max(demos, train_config) if config.num_neighbours else None
    torch.manual_seed(train_config.seed)
    model = RiclTransformer(config)
    if source is not None:
        copied = transfer_weights(source.model, model)
        print(f"initialised {len(copied)} tensors from {source.path}")
    if config.chunk_residual and not (source is not None and source.config.chunk_residual):
        model.zero_chunk_correction()  # start at replay: a base's head regresses whole chunks
    meta = CheckpointMeta(
        d_max=d_max,
        encoder_id=encoder.encoder_id,
        encoder_spec=encoder_spec,
        image_size=encoder.image_size,
        horizon=HORIZON,
        prompt_encoder_id=prompt_encoder_id(config.prompt_encoder),
    )
    return Checkpoint(model, meta, norm, tokenizer, words)


def _d_max(demos: list[DemoRecord], cfg: TrainConfig) -> float:
    """The largest query-to-nearest-neighbour distance in training (the layer's scale)."""
    nearest = training_neighbours(demos, 1, cfg.pool_size, cfg.seed, cfg.index_finished)
    d_max = float(nearest.distance[:, 0].max())
    if d_max <= 0:
        raise ValueError(
            "every query's nearest neighbour is at distance 0: are the demos "
            "duplicates of each other?"
        )
    return d_max


def transfer_weights(source: RiclTransformer, target: RiclTransformer) -> list[str]:
    """Copy every tensor whose name and shape agree; a neighbour-rank embedding table
    takes the source's rows it has room for. Returns the names copied."""
    wanted = target.state_dict()
    copied = []
    for name, value in source.state_dict().items():
        if name not in wanted:
            continue
        if wanted[name].shape == value.shape:
            wanted[name] = value.clone()
            copied.append(name)
        elif name == "group_emb.weight":  # base: one row (the query); RICL: K + 1
            wanted[name][-1] = value[-1]
            copied.append(name)
    target.load_state_dict(wanted)
    return copied


def served_training_set(demos: list[DemoRecord], ckpt: Checkpoint, seed: int) -> TrainingSet:
    """The demos as contexts retrieved the way the server retrieves for ``ckpt`` (its
    index_finished), for scoring what it serves."""
    served = TrainConfig(seed=seed, index_finished=ckpt.meta.index_finished)
    return training_set(demos, ckpt, served)


def training_set(
    demos: list[DemoRecord], ckpt: Checkpoint, cfg: TrainConfig, retrieval: bool = True
) -> TrainingSet:
    """``retrieval`` False: queries alone, whatever the checkpoint retrieves."""
    config = ckpt.config if retrieval else dataclasses.replace(ckpt.config, num_neighbours=0)
    k = config.num_neighbours
    neighbours = (
        training_neighbours(demos, k, cfg.pool_size, cfg.seed, cfg.index_finished) if k else None
    )
    prompts = sorted({d.prompt for d in demos})
    inputs = prompt_inputs(prompts, ckpt.config.prompt_encoder, ckpt.words)
    return TrainingSet(
        demos,
        neighbours,
        config,
        ckpt.norm,
        ckpt.tokenizer,
        dict(zip(prompts, inputs, strict=True)),
        copies=config.interpolates and cfg.heads != "chunk",
    )


def _record_data(
    ckpt: Checkpoint,
    data: TrainingSet,
    demos_dirs: list[Path] | Path,
    stage: str,
    init_from: str | Path | None = None,
) -> None:
    lengths = data.token_lengths()
    too_long = int((lengths > ckpt.config.max_action_tokens - 1).sum())
    if too_long:
        print(
            f"warning: {too_long} of {len(lengths)} action chunks have more than "
            f"{ckpt.config.max_action_tokens - 1} FAST tokens and are truncated"
        )
    folders = demos_dirs if isinstance(demos_dirs, list) else [demos_dirs]
    ckpt.meta.training.setdefault("stages", []).append(
        {
            "stage": stage,
            # names, not paths: a shipped checkpoint names no directory of this machine
            "demos_dirs": [Path(p).name for p in folders],
            "init_from": Path(init_from).name if init_from else None,
            "demos": len(data.demos),
            "tasks": len({d.task_id for d in data.demos}),
            "queries": len(data),
            "mean_action_tokens": float(lengths.mean()),
            "max_action_tokens": int(lengths.max()),
            "truncated_chunks": too_long,
        }
    )
    ckpt.meta.training.pop("log", None)  # a new stage starts a new loss log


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
    """Continue training a primed checkpoint on one task's demos, same objective and d_max.

    No aux loss: a task taught by uploading demos has no privileged labels."""
    out = Path(out)
    train_config = dataclasses.replace(train_config, aux_loss_weight=0.0)
    source = out if resume and (out / "config.json").is_file() else Path(from_checkpoint)
    ckpt = load_checkpoint(source)
    if encoder.encoder_id != ckpt.meta.encoder_id:
        raise ValueError(
            f"the checkpoint retrieves with {ckpt.meta.encoder_id} features, "
            f"the encoder given is {encoder.encoder_id}"
        )
    if source != out:
        shutil.rmtree(state_dir(out), ignore_errors=True)
    retriever = encoder if ckpt.config.num_neighbours else None
    demos = load_demos([Path(task_demos)], retriever, ckpt.config.image_size, cache_dir)
    data = training_set(demos, ckpt, train_config)
    if source != out:
        _record_data(ckpt, data, Path(task_demos), "finetune")
    return train(
        ckpt, data, out, train_config, resume=resume, progress=progress, cache_dir=cache_dir
    )


# --- calibrate ---------------------------------------------------------------------

LAMBDA_GRID = (20.0, 10.0, 7.0, 5.0, 3.0, 2.0, 1.0, 0.5)


@torch.no_grad()
def score_by_lambda(
    ckpt: Checkpoint,
    data: TrainingSet,
    rows: np.ndarray,
    lambdas: tuple[float, ...],
    head: str = "tokens",
) -> dict[float, float]:
    """The interpolated output's teacher-forced error for each lambda: for the tokens head
    the NLL per action token, for the chunk head the L1 to the true chunk (normalised)."""
    model, sums, counted = ckpt.model.eval(), dict.fromkeys(lambdas, 0.0), 0
    data.refresh_features(model, progress=False)
    generator = torch.Generator().manual_seed(0)
    for start in range(0, len(rows), 16):
        batch = data.batch(rows[start : start + 16], generator, Augment(shift=False))
        logits, chunk = model(batch.context)
        count = int((~batch.ignore).sum()) if head == "tokens" else len(batch.distance)
        for lam in lambdas:
            w = interpolation_weight_torch(batch.distance, ckpt.meta.d_max, lam)
            if head == "tokens":
                error = interpolated_nll(logits, batch.targets, batch.copy_tokens, w, batch.ignore)
            else:
                mixed = interpolated_chunk(chunk, batch.context.neighbour_chunks[:, 0], w)
                error = (mixed - batch.target_chunks).abs().mean()
            sums[lam] += float(error) * count
        counted += count
    return {lam: total / max(counted, 1) for lam, total in sums.items()}


CALIBRATION_SCORES = {"tokens": "nll_per_token", "chunk": "chunk_l1"}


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
    """Write into CHECKPOINT the lambda (of ``lambdas``) whose interpolated output has the
    lowest teacher-forced error on a seeded sample of the steps of DEMOS as queries, scored
    on the head it serves (tokens: NLL per token; chunk: L1 to the true chunk), and append
    the scores to its training record; the weights are untouched. One lambda given: set it."""
    if not lambdas or min(lambdas) <= 0:
        raise ValueError(f"serving lambdas must be positive, got {list(lambdas)}")
    ckpt = load_checkpoint(checkpoint)
    if not (ckpt.config.num_neighbours and ckpt.config.interpolation):
        raise ValueError(f"{checkpoint} has no interpolation layer to calibrate")
    head = ckpt.meta.default_head
    score = CALIBRATION_SCORES[head]
    if len(lambdas) == 1:
        scores = {lambdas[0]: float("nan")}
        rows = np.zeros(0)
    else:
        demos = load_demos([Path(demos_dir)], encoder, ckpt.config.image_size, cache_dir)
        data = served_training_set(demos, ckpt, seed)
        rng = np.random.default_rng(seed)
        rows = rng.choice(len(data), size=min(len(data), queries), replace=False)
        scores = score_by_lambda(ckpt, data, rows, lambdas, head)
    ckpt.meta.serve_lambda = min(scores, key=scores.__getitem__)
    ckpt.meta.serve_choices["serve_lambda"] = (
        f"set by hand to {lambdas[0]} (model.train calibrate with one lambda)"
        if len(lambdas) == 1
        else f"lowest teacher-forced {score} of the {head} head over {list(lambdas)} on "
        f"{len(rows)} queries from {Path(demos_dir).name}"
    )
    ckpt.meta.training.setdefault("calibrations", []).append(
        {
            "demos_dir": str(demos_dir),
            "queries": len(rows),
            "head": head,
            f"{score}_by_lambda": {str(k): v for k, v in scores.items()},
            "serve_lambda": ckpt.meta.serve_lambda,
        }
    )
    save_checkpoint(checkpoint, ckpt)
    return ckpt


def pretrain_front_end(
    demos_dirs: list[Path],
    init_from: str | Path,
    out: str | Path,
    steps: int,
    cfg: TrainConfig,
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
    progress: bool = True,
) -> Checkpoint:
    """INIT_FROM with its visual front end (and slot heads) trained alone for ``steps`` to
    locate every scene item (the demos' privileged labels); the rest of the network is
    copied unchanged. Inside the policy's loss the front end located items to 5.6 cm RMS
    after 3,800 steps; trained alone the same CNN locates a block to 0.4-0.7 cm (docs/
    RESULTS.md), and a CNN-only step costs a fraction of a whole-network step."""
    ckpt = load_checkpoint(init_from)
    demos = load_demos(demos_dirs, None, ckpt.config.image_size, cache_dir)
    data = training_set(demos, ckpt, cfg, retrieval=False)
    _front_end_stage(ckpt, data, steps, cfg, progress, init_from)
    save_checkpoint(out, ckpt)
    return ckpt


def _front_end_stage(
    ckpt: Checkpoint,
    data: TrainingSet,
    steps: int,
    cfg: TrainConfig,
    progress: bool,
    init_from: str | Path | None = None,
) -> None:
    """fit_front_end, recorded as a "front-end" stage of the checkpoint's training."""
    history = fit_front_end(ckpt.model, data, steps, cfg, progress)
    ckpt.meta.training.setdefault("stages", []).append(
        {"stage": "front-end", "init_from": Path(init_from).name if init_from else None,
         "steps": steps, "demos": len(data.demos),
         "slots_cm_last_50": float(np.mean(history[-50:]))}
    )  # fmt: skip


def fit_front_end(
    model: RiclTransformer, data: TrainingSet, steps: int, cfg: TrainConfig, progress: bool
) -> list[float]:
    """Train the front end and the slot heads alone on the slot loss; RMS cm per step."""
    labelled = np.flatnonzero(data.has_aux)
    if not len(labelled):
        raise ValueError("no privileged labels (demo_*.aux.npy): run python -m sim_client.labels")
    model.train()
    task_dims = model.config.aux_dim
    params = [*model.front_end.parameters(), *model.slot_heads.parameters()]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    history: list[float] = []
    bar = tqdm(range(steps), desc="front end", unit="step", disable=not progress)
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, steps, cfg)
        rows = rng.choice(labelled, cfg.batch_size)
        images = torch.from_numpy(data.images(rows))
        if cfg.shift:
            images = random_shift(images, torch.Generator().manual_seed(cfg.seed + step))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            features = model.front_end(images)
        labels = torch.from_numpy(data.aux[rows])
        loss = slot_loss(model.locate_items(features), labels, task_dims, _hand_frame(cfg))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        history.append(rms_cm(loss))
        bar.set_postfix(slots_cm=f"{np.mean(history[-50:]):.2f}")
    model.eval()
    return history


def set_serving(
    checkpoint: str | Path,
    reason: str,
    head: str | None = None,
    lam: float | None = None,
    hide_joints: bool | None = None,
    index_finished: bool | None = None,
    state_weight: float | None = None,
) -> Checkpoint:
    """Write serving defaults into CHECKPOINT's config, with ``reason`` (how they were
    chosen, e.g. "closed-loop gate, 10 episodes per priming task") recorded beside each
    value set; weights untouched."""
    if not reason.strip():
        raise ValueError("say how the serving values were chosen (reason)")
    ckpt = load_checkpoint(checkpoint)
    if lam is not None and lam <= 0:
        raise ValueError(f"the serving lambda must be positive, got {lam}")
    if state_weight is not None and state_weight < 0:
        raise ValueError(f"the retrieval state weight must be >= 0, got {state_weight}")
    if head is not None:
        ckpt.meta.check_head_trained(head)  # never mark an untrained head for serving
    for key, value in (("serve_head", head), ("serve_lambda", lam),
                       ("serve_hide_joints", hide_joints),
                       ("serve_index_finished", index_finished),
                       ("serve_state_weight", state_weight)):  # fmt: skip
        if value is not None:
            setattr(ckpt.meta, key, value)
            ckpt.meta.serve_choices[key] = reason
    save_checkpoint(checkpoint, ckpt)
    return ckpt


if __name__ == "__main__":  # the command line is model/train_cli.py
    from model.train_cli import main

    main()
