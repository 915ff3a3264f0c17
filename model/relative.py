"""The relative chunk head: a chunk predicted from the retrieved neighbours and how the
query differs from each, and from nothing else.

Per neighbour k it reads the neighbour's normalised chunk, the query's state minus the
neighbour's, and one camera's front-end features (the wrist's, by default) of the query
minus the neighbour's. It outputs a softmax mix of the K neighbours' chunks plus a
correction. It starts as the nearest neighbour's chunk, retrieve-and-play: the mix's
logits are biased to the nearest and the correction is zero.

Why no prompt, no absolute image and no hidden state of the transformer: a head that
sees what the task is can learn each priming task's motion and ignore its neighbours.
That is what the v3 networks did, and on tasks outside priming their own chunks were worse
than replay. This one can only learn how a demo's actions change when the scene, seen
from the hand, and the arm differ from the demo's, which is not specific to a task. It
predicts held-out demos' chunks better than replay does, teacher-forced, but in closed loop
it still succeeds less often than replay (docs/RESULTS.md, "A relative chunk head").

With ``cue_dim`` it also reads, per neighbour, the object cue (model.cue): where the object
that neighbour's demo grasps is in the query's frames, and how far that is from where it was
in the neighbour's own. That is still no prompt and no absolute image of the scene, and it is
what lifts it above replay on the held-out tasks (docs/RESULTS.md, "The object cue").
"""

from __future__ import annotations

import torch
import torch.nn as nn

NEAREST_BIAS = 3.0  # softmax logit added to the nearest neighbour: starts at ~0.87 of the mix


class RelativeChunkHead(nn.Module):
    def __init__(
        self,
        neighbours: int,
        horizon: int,
        action_dim: int,
        state_dim: int,
        feature_dim: int,
        hidden: int = 512,
        dropout: float = 0.1,
        cue_dim: int = 0,
    ) -> None:
        """``cue_dim``: width of each neighbour's object cue inputs (model.cue; 0: none)."""
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.cue_dim = cue_dim
        chunk_values = horizon * action_dim
        self.per_neighbour = nn.Sequential(
            nn.Linear(chunk_values + state_dim + feature_dim + cue_dim, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
        )
        self.rank_emb = nn.Parameter(torch.zeros(neighbours, hidden))
        self.out = nn.Sequential(
            nn.Linear(neighbours * hidden, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, chunk_values + neighbours),
        )
        nearest = torch.zeros(neighbours)
        nearest[0] = NEAREST_BIAS
        self.register_buffer("nearest_bias", nearest, persistent=False)

    def start_at_neighbour(self) -> None:
        """Zero the last layer: the head then outputs (almost) the nearest neighbour's chunk."""
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)

    def forward(
        self,
        neighbour_chunks: torch.Tensor,
        state_offsets: torch.Tensor,
        feature_offsets: torch.Tensor,
        cues: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, K, horizon, action_dim) chunks, (B, K, state_dim) query minus neighbour states,
        (B, K, feature_dim) query minus neighbour features, (B, K, cue_dim) object cue
        inputs when the head reads them -> (B, horizon, action_dim)."""
        chunks = neighbour_chunks.flatten(2).float()
        parts = [chunks, state_offsets.float(), feature_offsets.float()]
        if self.cue_dim:
            if cues is None or cues.shape[-1] != self.cue_dim:
                got = None if cues is None else tuple(cues.shape)
                raise ValueError(f"this head reads {self.cue_dim} object cue inputs per "
                                 f"neighbour (model.cue), got {got}")  # fmt: skip
            parts.append(cues.float())
        inputs = torch.cat(parts, dim=-1)
        hidden = self.per_neighbour(inputs) + self.rank_emb
        out = self.out(hidden.flatten(1))
        correction, logits = out[:, : chunks.shape[-1]], out[:, chunks.shape[-1] :]
        mix = (logits + self.nearest_bias).softmax(-1)
        chunk = (mix[..., None] * chunks).sum(1) + correction
        return chunk.view(-1, self.horizon, self.action_dim)
