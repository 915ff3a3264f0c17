"""RICL's action interpolation layer.

w = exp(-lambda * d / d_max) with d the L2 distance between the query's and its
nearest neighbour's top-image retrieval embeddings (clipped to [0, d_max]); per
action-token position t

    p_t = w * one_hot(a'_t) + (1 - w) * softmax(logits_t)

with a'_t the nearest neighbour's token aligned by *coefficient offset*: the first of the
neighbour's tokens covering the DCT coefficients from the one the query's position t
starts at (model/decoding.py, ``FastTokenizer.next_token_table``), since BPE cuts two
similar chunks at different places. Without the length grammar every token counts as
one coefficient, which is the paper's index-aligned layer. The loss is
-log(clip(p, 1e-9, 1)) on the query's tokens; decoding is greedy over p.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

DEFAULT_LAMBDA = 10.0
MIN_PROBABILITY = 1e-9


def interpolation_weight(
    distance: np.ndarray | float, d_max: float, lam: float = DEFAULT_LAMBDA
) -> np.ndarray:
    """exp(-lambda * clip(d, 0, d_max) / d_max); 1 at d = 0."""
    if d_max <= 0:
        raise ValueError(f"d_max must be positive, got {d_max}")
    scaled = np.clip(np.asarray(distance, dtype=np.float64), 0.0, d_max) / d_max
    return np.exp(-lam * scaled).astype(np.float32)


def interpolated_probs(
    logits: torch.Tensor, neighbour_tokens: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """(B, L, V) logits, (B, L) aligned neighbour tokens, (B,) weights -> (B, L, V) probs."""
    one_hot = F.one_hot(neighbour_tokens, logits.shape[-1]).to(logits.dtype)
    w = weight.to(logits.dtype)[:, None, None]
    return w * one_hot + (1 - w) * logits.softmax(-1)


def interpolated_nll(
    logits: torch.Tensor,
    targets: torch.Tensor,
    neighbour_tokens: torch.Tensor,
    weight: torch.Tensor,
    ignore: torch.Tensor,
) -> torch.Tensor:
    """Mean -log p(target) over positions where ``ignore`` is False."""
    targets = targets.masked_fill(ignore, 0)  # ignored targets may be unpredictable ids (PAD)
    log_softmax = logits.log_softmax(-1).gather(-1, targets[..., None]).squeeze(-1)
    w = weight.to(logits.dtype)[:, None]
    copied = (neighbour_tokens == targets).to(logits.dtype)
    p = w * copied + (1 - w) * log_softmax.exp()
    nll = -p.clamp(MIN_PROBABILITY, 1.0).log()
    keep = (~ignore).to(logits.dtype)
    return (nll * keep).sum() / keep.sum().clamp(min=1.0)


def plain_nll(logits: torch.Tensor, targets: torch.Tensor, ignore: torch.Tensor) -> torch.Tensor:
    """Cross-entropy without interpolation (the ablation and the base VLA)."""
    targets = targets.masked_fill(ignore, 0)
    nll = F.cross_entropy(logits.transpose(1, 2), targets, reduction="none")
    keep = (~ignore).to(logits.dtype)
    return (nll * keep).sum() / keep.sum().clamp(min=1.0)


def interpolated_chunk(
    chunk: torch.Tensor, nearest: torch.Tensor | float, w: torch.Tensor
) -> torch.Tensor:
    """REGENT's interpolation in action space: w * the nearest neighbour's chunk + (1 - w) *
    the network's, per query (chunk (B, H, D), nearest (B, H, D) or 0, w (B,))."""
    weight = w[:, None, None]
    return weight * nearest + (1 - weight) * chunk


def interpolation_weight_torch(
    distance: torch.Tensor, d_max: float, lam: float = DEFAULT_LAMBDA
) -> torch.Tensor:
    """The same weight for a batch of distances, as a tensor."""
    if d_max <= 0:
        raise ValueError(f"d_max must be positive, got {d_max}")
    return torch.exp(-lam * distance.clamp(0.0, d_max) / d_max)
