"""Samples -> padded tensors for the network; shared by training and inference."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.model import Context, RiclConfig


@dataclass
class Sample:
    """One query with its retrieved groups (nearest first); arrays have the query last."""

    features: np.ndarray  # (G, 3, tokens, dim), G = K + 1
    prompts: np.ndarray  # (G, prompt_dim) float or (G, words) int64
    states: np.ndarray  # (G, 8) normalised
    neighbour_tokens: list[list[int]]  # K FAST token lists (no BOS/EOS)
    nearest_distance: float  # L2 to the nearest neighbour (0 when K = 0)
    query_tokens: list[int] | None = None  # training target (no BOS/EOS)
    # The nearest neighbour's tokens as the interpolation layer offers them
    # (model.decoding): per query token + EOS when training, per coefficient offset
    # at inference. None: the neighbour's tokens by index (the paper's layer).
    copy_tokens: list[int] | None = None


@dataclass
class Batch:
    context: Context
    targets: torch.Tensor  # (B, Lq) next tokens; PAD where ignored (training only)
    ignore: torch.Tensor  # (B, Lq) True where the loss is not taken
    copy_tokens: torch.Tensor  # training: (B, Lq) aligned with targets; inference: copy table
    distance: torch.Tensor  # (B,)


def clip_tokens(tokens: list[int], config: RiclConfig) -> list[int]:
    """At most max_action_tokens - 1 tokens, so that the EOS still fits."""
    return list(tokens[: config.max_action_tokens - 1])


def _pad(rows: list[list[int]], length: int, value: int) -> torch.Tensor:
    out = torch.full((len(rows), length), value, dtype=torch.long)
    for i, row in enumerate(rows):
        out[i, : len(row)] = torch.tensor(row[:length], dtype=torch.long)
    return out


def _copies(sample: Sample, config: RiclConfig, training: bool) -> list[int]:
    if not config.num_neighbours:
        return [config.eos_id]
    if sample.copy_tokens is None:
        return [*clip_tokens(sample.neighbour_tokens[0], config), config.eos_id]
    if training and sample.query_tokens is not None:
        return sample.copy_tokens[: len(clip_tokens(sample.query_tokens, config)) + 1]
    return list(sample.copy_tokens)


def collate(samples: list[Sample], config: RiclConfig, training: bool) -> Batch:
    """Pad to the batch's longest sequence. At inference the query is BOS only."""
    k, cfg = config.num_neighbours, config
    for s in samples:
        if len(s.neighbour_tokens) != k or len(s.features) != k + 1:
            raise ValueError(
                f"a sample has {len(s.neighbour_tokens)} neighbours and "
                f"{len(s.features)} groups; the model takes {k} and {k + 1}"
            )
    neighbours = [
        [[cfg.bos_id, *clip_tokens(t, cfg), cfg.eos_id] for t in s.neighbour_tokens]
        for s in samples
    ]
    neighbour_len = max((len(t) for n in neighbours for t in n), default=0)
    neighbour_actions = (
        torch.stack([_pad(n, neighbour_len, cfg.pad_id) for n in neighbours])
        if k
        else torch.zeros(len(samples), 0, 0, dtype=torch.long)
    )
    if training:
        targets_list = [[*clip_tokens(s.query_tokens or [], cfg), cfg.eos_id] for s in samples]
        query_len = max(len(t) for t in targets_list)
        query_actions = _pad([[cfg.bos_id, *t[:-1]] for t in targets_list], query_len, cfg.pad_id)
        targets = _pad(targets_list, query_len, cfg.pad_id)
    else:
        query_len = cfg.max_action_tokens
        query_actions = torch.full((len(samples), 1), cfg.bos_id, dtype=torch.long)
        targets = torch.full((len(samples), query_len), cfg.pad_id, dtype=torch.long)
    copies = [_copies(s, cfg, training) for s in samples]
    copy_len = query_len if training else max(query_len, max(len(c) for c in copies))
    context = Context(
        images=torch.from_numpy(np.stack([s.features for s in samples])),
        prompts=torch.from_numpy(np.stack([s.prompts for s in samples])),
        states=torch.from_numpy(np.stack([s.states for s in samples]).astype(np.float32)),
        neighbour_actions=neighbour_actions,
        query_actions=query_actions,
    )
    return Batch(
        context,
        targets,
        targets == cfg.pad_id,
        _pad(copies, copy_len, cfg.eos_id),
        torch.tensor([s.nearest_distance for s in samples], dtype=torch.float32),
    )
