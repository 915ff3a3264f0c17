"""A training batch, and padding token lists into tensors (training and inference)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.model import Context


@dataclass
class Batch:
    context: Context
    targets: torch.Tensor  # (B, Lq) next tokens; PAD where ignored
    ignore: torch.Tensor  # (B, Lq) True where the token loss is not taken
    copy_tokens: torch.Tensor  # (B, Lq) the interpolation layer's copy, aligned with targets
    distance: torch.Tensor  # (B,) L2 to the nearest neighbour (0 without neighbours)
    target_chunks: torch.Tensor  # (B, horizon, action_dim) normalised, for the chunk head
    # (B, aux_dim) privileged targets in metres and a (B,) mask of the rows that have them
    aux: torch.Tensor | None = None
    has_aux: torch.Tensor | None = None


def pad_tokens(rows: list[list[int]], length: int, value: int) -> torch.Tensor:
    """(len(rows), length) long: each row cut or padded with ``value`` to ``length``."""
    out = torch.full((len(rows), length), value, dtype=torch.long)
    for i, row in enumerate(rows):
        row = row[:length]
        out[i, : len(row)] = torch.tensor(row, dtype=torch.long)
    return out


STATE_HIDDEN = 3.0  # outside the normalised range [-1, 1]: never a real joint position
JOINTS = 7  # the state's joint positions; the gripper's closure stays visible


def hide_joints(states: torch.Tensor) -> torch.Tensor:
    """Normalised states (..., 8) with the joint positions replaced by ``STATE_HIDDEN``."""
    hidden = states.clone()
    hidden[..., :JOINTS] = STATE_HIDDEN
    return hidden
