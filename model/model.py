"""The RICL-VLA network: a learned visual front end and a small transformer over retrieved
groups + the query, with two action heads.

Context (``K = num_neighbours`` retrieved groups, nearest first, then the query)::

    neighbour k: [top] [side] [wrist] [prompt] [state] [chunk]
    query      : [top] [side] [wrist] [prompt] [state] [BOS] -> a_1 ... a_n [EOS]

A camera token is the projection of the front end's features of that image
(model.vision: keypoints + channel means); the query's come from its pixels, a
neighbour's from its stored features. A neighbour's whole 15-step action chunk is one
token (its normalised values, projected); RICL spells it as ~35 FAST tokens, which
made a 4-neighbour context ~300 tokens and training 5x slower than the base here.
The nearest neighbour's FAST tokens still drive the action interpolation layer.

Attention: every prefix token (all groups, the query's prefix) sees every other one;
the query's action tokens, from BOS on, are causal over themselves and see the whole
prefix. No padding is ever attended to: prefixes have a fixed length and action
sequences are padded on the right, behind the causal mask.

Heads, both read from the query:
* ``tokens``: FAST tokens, autoregressive (the paper's π0-FAST head; the output
  embedding is tied to the input one, as in nanoGPT);
* ``chunk``: the whole normalised chunk regressed from BOS's hidden state in one pass.

The base VLA is this network with ``num_neighbours = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

from model import cue
from model.gate import THRESHOLD, ContextGate
from model.interpolation import interpolated_probs
from model.relative import RelativeChunkHead
from model.vision import VisualFrontEnd

if TYPE_CHECKING:
    from model.decoding import ActionGrammar

PREFIX_SLOTS = 5  # 3 cameras, prompt, state
CHUNK_SLOT = PREFIX_SLOTS  # a neighbour's action chunk
BOS_SLOT = PREFIX_SLOTS + 1  # the query's BOS; its action tokens follow
CHUNK_HEADS = ("hidden", "relative")


@dataclass
class RiclConfig:
    num_neighbours: int = 4  # retrieved groups in context; 0 = the base VLA
    cameras: int = 3
    image_size: int = 96  # the front end's input side, per camera
    conv_width: int = 32
    keypoints: int = 32  # spatial-softmax keypoints per camera
    state_dim: int = 8
    action_dim: int = 8
    horizon: int = 15
    prompt_encoder: str = "minilm"  # "minilm" (frozen, 384-d input) or "learned" (word ids)
    prompt_dim: int = 384  # width of a minilm prompt embedding
    prompt_vocab: int = 0  # learned: number of word ids
    action_vocab: int = 1024  # FAST BPE vocabulary size
    max_action_tokens: int = 48  # longest action sequence, EOS included
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 8
    mlp_ratio: int = 4
    interpolation: bool = True  # RICL's action interpolation layer (off: ablation, base VLA)
    interpolation_lambda: float = 10.0
    # The chunk head regresses a correction added to the nearest neighbour's chunk, so a
    # network that has learned nothing replays the neighbour (needs num_neighbours > 0)
    chunk_residual: bool = False
    # "hidden": the chunk head reads BOS's hidden state; "relative": model.relative's head
    # reads only the neighbours and how the query differs from them (needs neighbours)
    chunk_head: str = "hidden"
    relative_camera: int = 2  # the camera whose features the relative head compares (wrist)
    # the relative head also reads the object cue (model.cue): where each neighbour's grasped
    # object is in the query's frames; a stored step's features then carry its cue columns
    object_cue: bool = False
    # model.gate's context gate: where it says the neighbours do not show the prompt's task,
    # the chunk of the transformer over the query alone (the base VLA's weights) is served
    context_gate: bool = False
    aux_dim: int = 5  # the training-only aux head's output (where the task's object is)
    aux_slots: int = 12  # scene-item slots the per-camera aux heads locate (training only)

    @property
    def interpolates(self) -> bool:
        """Whether the action interpolation layer mixes in a neighbour (it needs some)."""
        return self.interpolation and self.num_neighbours > 0

    @property
    def pad_id(self) -> int:
        return self.action_vocab

    @property
    def bos_id(self) -> int:
        return self.action_vocab + 1

    @property
    def eos_id(self) -> int:
        return self.action_vocab + 2

    @property
    def vocab_size(self) -> int:
        return self.action_vocab + 3

    @property
    def feature_dim(self) -> int:
        """Width of one camera's front-end features."""
        return 2 * self.keypoints + 2 * self.conv_width

    @property
    def stored_feature_dim(self) -> int:
        """Width of one camera's row in what a store caches per step: the front end's
        features, then the object cue's columns when the network reads the cue."""
        return self.feature_dim + (cue.STEP_WIDTH if self.object_cue else 0)


@dataclass
class Decoded:
    tokens: torch.Tensor  # (B, max_action_tokens) ids; everything after the first EOS is EOS
    # (B,) share of the decoded tokens where the network's own choice (argmax of its
    # masked logits) differs from the neighbour's copy; 0 without a copy table
    differs_from_copy: torch.Tensor
    passes: int = 0  # forward passes after the prefill
    drafted: int = 0  # speculative decoding: draft positions verified (per batch)
    accepted: int = 0  # ... and how many of them greedy decoding kept


@dataclass
class Context:
    """One batch of contexts: B queries, each with K retrieved groups."""

    query_images: torch.Tensor  # (B, cameras, S, S, 3) uint8 (unused with query_features)
    neighbour_features: torch.Tensor  # (B, K, cameras, feature_dim) front-end features
    prompts: torch.Tensor  # (B, K + 1, prompt_dim) float, or (B, K + 1, words) long; query last
    states: torch.Tensor  # (B, K + 1, state_dim) normalised; query last
    neighbour_chunks: torch.Tensor  # (B, K, horizon, action_dim) normalised
    query_actions: torch.Tensor  # (B, Lq) long: BOS, tokens so far (PAD past the end)
    # (B, cameras, feature_dim): the query's front-end features, computed beforehand (training
    # on a frozen front end); None: the front end reads query_images
    query_features: torch.Tensor | None = None
    # (B, K, cue.INPUT_WIDTH): the object cue's inputs (config.object_cue only)
    cues: torch.Tensor | None = None
    # (B, K, 3): each neighbour's grasp colour (model.cue; NaN: none), for the context gate
    grasp_colours: torch.Tensor | None = None


class LayerCache:
    """Keys and values of one layer, preallocated for the whole decode (no re-concatenation)."""

    def __init__(self, batch: int, heads: int, capacity: int, head_dim: int) -> None:
        self.k = torch.empty(batch, heads, capacity, head_dim)
        self.v = torch.empty(batch, heads, capacity, head_dim)
        self.length = 0

    def append(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        end = self.length + k.shape[2]
        self.k[:, :, self.length : end] = k
        self.v[:, :, self.length : end] = v
        self.length = end
        return self.k[:, :, :end], self.v[:, :, :end]

    def truncate(self, length: int) -> None:
        """Forget every position from ``length`` on (rejected draft tokens)."""
        if not 0 <= length <= self.length:
            raise ValueError(f"cannot truncate a cache of {self.length} positions to {length}")
        self.length = length


class SelfAttention(nn.Module):
    def __init__(self, config: RiclConfig) -> None:
        super().__init__()
        self.n_heads = config.n_heads
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.proj = nn.Linear(config.d_model, config.d_model)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor | None, cache: LayerCache | None = None
    ) -> torch.Tensor:
        """allowed: (L, T) attention mask, or None to attend to every key."""
        batch, length, width = x.shape
        q, k, v = self.qkv(x).split(width, dim=2)
        q, k, v = (t.view(batch, length, self.n_heads, -1).transpose(1, 2) for t in (q, k, v))
        if cache is not None:
            k, v = cache.append(k.to(cache.k.dtype), v.to(cache.v.dtype))
            q = q.to(k.dtype)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        return self.proj(y.transpose(1, 2).reshape(batch, length, width))


class Block(nn.Module):
    def __init__(self, config: RiclConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.d_model)
        self.attn = SelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.d_model)
        hidden = config.mlp_ratio * config.d_model
        self.mlp = nn.Sequential(
            nn.Linear(config.d_model, hidden), nn.GELU(), nn.Linear(hidden, config.d_model)
        )

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor | None, cache: LayerCache | None = None
    ) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), allowed, cache)
        return x + self.mlp(self.ln_2(x))


class RiclTransformer(nn.Module):
    def __init__(self, config: RiclConfig) -> None:
        super().__init__()
        if config.chunk_residual and not config.num_neighbours:
            raise ValueError("chunk_residual adds the nearest neighbour's chunk: needs neighbours")
        if config.chunk_head not in CHUNK_HEADS:
            raise ValueError(f"chunk_head must be one of {CHUNK_HEADS}, got {config.chunk_head!r}")
        if config.chunk_head == "relative" and not config.num_neighbours:
            raise ValueError(
                "the relative chunk head compares the query with neighbours: needs some"
            )
        if config.object_cue and config.chunk_head != "relative":
            raise ValueError("the object cue is read by the relative chunk head: needs "
                             "chunk_head='relative'")  # fmt: skip
        if config.context_gate and not config.object_cue:
            raise ValueError("the context gate reads the neighbours' grasp colours: needs "
                             "object_cue (and so the relative chunk head)")  # fmt: skip
        if config.context_gate and config.prompt_encoder != "minilm":
            raise ValueError("the context gate reads the prompt as a vector: needs "
                             "prompt_encoder='minilm'")  # fmt: skip
        self.config = config
        d = config.d_model
        self.front_end = VisualFrontEnd(config.cameras, config.conv_width, config.keypoints)
        self.image_proj = nn.Linear(config.feature_dim, d)
        self.camera_emb = nn.Parameter(torch.zeros(config.cameras, d))
        if config.prompt_encoder == "minilm":
            self.prompt_proj: nn.Module = nn.Linear(config.prompt_dim, d)
        elif config.prompt_encoder == "learned":
            self.prompt_proj = nn.EmbeddingBag(
                max(config.prompt_vocab, 2), d, mode="mean", padding_idx=0
            )
        else:
            raise ValueError(f"unknown prompt_encoder {config.prompt_encoder!r}")
        self.state_proj = nn.Linear(config.state_dim, d)
        chunk_values = config.horizon * config.action_dim
        self.chunk_proj = nn.Linear(chunk_values, d)
        self.token_emb = nn.Embedding(config.vocab_size, d)
        self.slot_emb = nn.Embedding(BOS_SLOT + config.max_action_tokens, d)
        self.group_emb = nn.Embedding(config.num_neighbours + 1, d)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, config.vocab_size, bias=False)
        self.head.weight = self.token_emb.weight  # tied, as in nanoGPT
        self.chunk_head = nn.Sequential(
            nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, chunk_values)
        )
        # Training only: regress privileged targets (where the task's object is and where it
        # goes) from BOS, so the front end learns to locate objects (model.train, aux loss).
        self.aux_head = nn.Linear(d, config.aux_dim)
        # ... and, per camera, every scene item's (x, y, z) read linearly off that camera's
        # front-end features: the capability probe's read-out, here a loss on the keypoints.
        self.slot_heads = nn.ModuleList(
            nn.Linear(config.feature_dim, 3 * config.aux_slots) for _ in range(config.cameras)
        )
        self.relative_head = (
            RelativeChunkHead(
                config.num_neighbours,
                config.horizon,
                config.action_dim,
                config.state_dim,
                config.feature_dim,
                cue_dim=cue.INPUT_WIDTH if config.object_cue else 0,
            )
            if config.chunk_head == "relative"
            else None
        )
        self.context_gate = (
            ContextGate(config.prompt_dim, config.horizon, config.action_dim, config.state_dim)
            if config.context_gate
            else None
        )
        never = torch.zeros(config.vocab_size)
        never[[config.pad_id, config.bos_id]] = float("-inf")
        self.register_buffer("never_predicted", never, persistent=False)
        self.apply(_init_weights)
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") and "blocks" in name:  # residual projections
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * config.n_layers))
        if self.relative_head is not None:
            self.relative_head.start_at_neighbour()

    def zero_chunk_correction(self) -> None:
        """A residual head's last layer to zero: the network then outputs the neighbour's
        chunk, retrieve-and-play, and training learns the corrections from there."""
        last = self.chunk_head[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- context embedding -----------------------------------------------------

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """(N, cameras, S, S, 3) uint8 -> (N, cameras, feature_dim): what a store caches."""
        return self.front_end(images)

    def _prefix(
        self, camera_features: torch.Tensor, prompts: torch.Tensor, states: torch.Tensor
    ) -> torch.Tensor:
        """(B, G, cameras, F), (B, G, ...), (B, G, state) -> (B, G, PREFIX_SLOTS, d)."""
        batch, groups = camera_features.shape[:2]
        cams = self.image_proj(camera_features.float()) + self.camera_emb
        if self.config.prompt_encoder == "learned":
            prompt = self.prompt_proj(prompts.reshape(batch * groups, -1))
            prompt = prompt.view(batch, groups, 1, -1)
        else:
            prompt = self.prompt_proj(prompts.float())[:, :, None]
        state = self.state_proj(states.float())[:, :, None]
        return torch.cat([cams, prompt, state], dim=2)

    def _positions(
        self, query_len: int, device: torch.device, alone: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Group and slot id of every position of the flattened context; ``alone``: of the
        query's group without the neighbours' (its group id is still K)."""
        k = self.config.num_neighbours
        shown = 0 if alone else k
        neighbour_slots = torch.arange(CHUNK_SLOT + 1).repeat(shown)
        neighbour_groups = torch.arange(shown).repeat_interleave(CHUNK_SLOT + 1)
        query_slots = torch.cat([torch.arange(PREFIX_SLOTS), BOS_SLOT + torch.arange(query_len)])
        slot = torch.cat([neighbour_slots, query_slots]).to(device)
        group = torch.cat([neighbour_groups, torch.full((len(query_slots),), k)]).to(device)
        return group, slot

    def embed(self, ctx: Context) -> torch.Tensor:
        """Context -> (B, T, d): K groups of CHUNK_SLOT + 1 tokens, then the query."""
        return self._embed(ctx)[0]

    def _embed(self, ctx: Context) -> tuple[torch.Tensor, torch.Tensor]:
        """embed() and the query's front-end features (B, cameras, feature_dim)."""
        cfg, k = self.config, self.config.num_neighbours
        query_len = ctx.query_actions.shape[-1]
        if query_len > cfg.max_action_tokens:
            raise ValueError(
                f"action sequence of {query_len} tokens; max_action_tokens is "
                f"{cfg.max_action_tokens}"
            )
        query_features = self.query_features(ctx)[:, None]
        features = torch.cat([ctx.neighbour_features.to(query_features.dtype), query_features], 1)
        prefix = self._prefix(features, ctx.prompts, ctx.states)  # (B, K + 1, 5, d)
        batch = prefix.shape[0]
        parts = []
        if k:
            chunks = self.chunk_proj(ctx.neighbour_chunks.flatten(2).float())[:, :, None]
            parts.append(
                torch.cat([prefix[:, :k], chunks], dim=2).reshape(batch, -1, prefix.shape[-1])
            )
        parts += [prefix[:, k], self.token_emb(ctx.query_actions)]
        group, slot = self._positions(query_len, prefix.device)
        x = torch.cat(parts, dim=1) + self.slot_emb(slot) + self.group_emb(group)
        return x, query_features[:, 0]

    def attention_mask(
        self, query_len: int, device: torch.device, alone: bool = False
    ) -> torch.Tensor:
        """(T, T) True where position i may attend to key j (the same for every context)."""
        _, slot = self._positions(query_len, device, alone)
        action = slot >= BOS_SLOT
        causal = slot[None, :] <= slot[:, None]
        return ~action[None, :] | (action[:, None] & action[None, :] & causal)

    # --- forward / decoding ------------------------------------------------------

    def _run(
        self, x: torch.Tensor, allowed: torch.Tensor | None, cache: list[LayerCache] | None = None
    ) -> torch.Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x, allowed, cache[i] if cache else None)
        return self.ln_f(x)

    def logits_of(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.head(hidden) + self.never_predicted

    def chunk_of(
        self, bos_hidden: torch.Tensor, ctx: Context, query_features: torch.Tensor
    ) -> torch.Tensor:
        """(B, d) hidden state at BOS -> (B, horizon, action_dim) normalised chunk: the
        head's output, plus the nearest neighbour's chunk for a residual head; a relative
        head reads the context and the query's (B, cameras, F) features instead."""
        cfg = self.config
        if self.relative_head is not None:
            return self.relative_chunk(ctx, query_features[:, cfg.relative_camera])
        chunk = self.chunk_head(bos_hidden).float().view(-1, cfg.horizon, cfg.action_dim)
        if cfg.chunk_residual:
            chunk = chunk + ctx.neighbour_chunks[:, 0].float()
        return chunk

    def forward(self, ctx: Context) -> tuple[torch.Tensor, torch.Tensor]:
        """Token logits (B, Lq, vocab) for the query's next tokens, and the regressed chunk."""
        logits, chunk, _, _ = self.forward_with_aux(ctx)
        return logits, chunk

    def forward_with_aux(
        self, ctx: Context
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """forward(), the aux head's (B, aux_dim) output and the slot heads' (B, cameras,
        aux_slots, 3) scene-item positions."""
        query_len = ctx.query_actions.shape[-1]
        x, features = self._embed(ctx)
        hidden = self._run(x, self.attention_mask(query_len, x.device))[:, -query_len:]
        bos = hidden[:, 0]
        logits, chunk = self.logits_of(hidden).float(), self.chunk_of(bos, ctx, features)
        return logits, chunk, self.aux_head(bos).float(), self.locate_items(features)

    def locate_items(self, features: torch.Tensor) -> torch.Tensor:
        """(B, cameras, feature_dim) front-end features -> (B, cameras, aux_slots, 3): each
        camera's slot head's scene-item positions (training only)."""
        slots = [head(features[:, c].float()) for c, head in enumerate(self.slot_heads)]
        return torch.stack(slots, dim=1).view(len(features), len(self.slot_heads), -1, 3).float()

    @torch.no_grad()
    def predict_chunk(self, ctx: Context) -> torch.Tensor:
        """The chunk head alone: one pass over the context with just BOS as the query's
        actions (a relative head needs no pass of the transformer)."""
        return self.predict_gated_chunk(ctx)[0]

    @torch.no_grad()
    def predict_gated_chunk(self, ctx: Context) -> tuple[torch.Tensor, torch.Tensor | None]:
        """predict_chunk() and, with the context gate, its (B,) probabilities: the rows
        below model.gate.THRESHOLD take the chunk of the query alone (query_alone_chunk)."""
        if self.relative_head is not None:
            if self.context_gate is None:
                return self.relative_chunk_of(ctx), None
            # the gate reads no image: decide first, then compute each row's chunk once
            follow = self.gate_logits(ctx).sigmoid()
            declined = follow < THRESHOLD
            cfg = self.config
            chunk = torch.empty(len(follow), cfg.horizon, cfg.action_dim, device=follow.device)
            if (~declined).any():
                chunk[~declined] = self.relative_chunk_of(_rows(ctx, ~declined))
            if declined.any():
                chunk[declined] = self.query_alone_chunk(_rows(ctx, declined))
            return chunk, follow
        x, features = self._embed(ctx)
        hidden = self._run(x, self.attention_mask(1, x.device))[:, -1]
        return self.chunk_of(hidden, ctx, features), None

    def query_features(self, ctx: Context) -> torch.Tensor:
        """(B, cameras, feature_dim): the query's front-end features, given or computed."""
        if ctx.query_features is None:
            return self.front_end(ctx.query_images)
        return ctx.query_features.float()

    def relative_query_features(self, ctx: Context) -> torch.Tensor:
        """(B, feature_dim): the query's features of the camera the relative head compares,
        given or computed (the front end runs on that camera alone)."""
        camera = self.config.relative_camera
        if ctx.query_features is None:
            return self.front_end.camera(ctx.query_images, camera)
        return ctx.query_features[:, camera].float()

    def relative_chunk_of(self, ctx: Context) -> torch.Tensor:
        """relative_chunk() with the query's features given or computed."""
        return self.relative_chunk(ctx, self.relative_query_features(ctx))

    def gate_logits(self, ctx: Context) -> torch.Tensor:
        """(B,) the context gate's logits that the neighbours show the prompt's task."""
        assert self.context_gate is not None, "this network has no context gate"
        if ctx.grasp_colours is None or ctx.cues is None:
            raise ValueError("the context gate reads the neighbours' grasp colours and object "
                             "cues: the context has none")  # fmt: skip
        return self.context_gate(
            ctx.prompts[:, -1],
            ctx.neighbour_chunks,
            ctx.states[:, -1:].float() - ctx.states[:, :-1].float(),
            ctx.grasp_colours,
            ctx.cues,
        )

    def query_alone_chunk(self, ctx: Context) -> torch.Tensor:
        """(B, horizon, action_dim): the transformer's chunk head over the query's group
        alone, no neighbour in it: for a gated network's trunk (the base VLA's weights,
        model.train.gated_checkpoint) exactly what the base computes."""
        cfg = self.config
        features = self.query_features(ctx)[:, None]
        prefix = self._prefix(features, ctx.prompts[:, -1:], ctx.states[:, -1:])[:, 0]
        bos = torch.full((len(prefix), 1), cfg.bos_id, dtype=torch.long, device=prefix.device)
        group, slot = self._positions(1, prefix.device, alone=True)
        x = torch.cat([prefix, self.token_emb(bos)], 1)
        x = x + self.slot_emb(slot) + self.group_emb(group)
        hidden = self._run(x, self.attention_mask(1, prefix.device, alone=True))[:, -1]
        return self.chunk_head(hidden).float().view(-1, cfg.horizon, cfg.action_dim)

    def relative_chunk(self, ctx: Context, query_features: torch.Tensor) -> torch.Tensor:
        """The relative head's (B, horizon, action_dim) chunk (model.relative), from the
        query's (B, feature_dim) features of its camera."""
        assert self.relative_head is not None, "this network's chunk head is not relative"
        camera = self.config.relative_camera
        query_state = ctx.states[:, -1:].float()
        return self.relative_head(
            ctx.neighbour_chunks,
            query_state - ctx.states[:, :-1].float(),
            query_features[:, None] - ctx.neighbour_features[:, :, camera].float(),
            ctx.cues,
        )

    @torch.no_grad()
    def generate(
        self,
        ctx: Context,
        copy_table: torch.Tensor | None = None,
        weight: torch.Tensor | None = None,
        grammar: ActionGrammar | None = None,
        draft: int = 0,
    ) -> Decoded:
        """Greedy token decoding with a key/value cache; ``ctx.query_actions`` must be just BOS.

        copy_table (B, U): entry u is the nearest neighbour's token once u units of the
        chunk are decoded (model.decoding); weight (B,): interpolation weights; both None
        decodes the network alone. A unit is a coefficient under ``grammar``, which also
        masks tokens that would not end in a whole chunk; without it a unit is a token.

        ``draft`` > 0 (with a copy table): speculative decoding with the copy table as the
        draft. Each pass feeds the token just chosen and the next ``draft`` tokens the copy
        table spells from there, then keeps the longest prefix greedy decoding would have
        chosen; the tokens are those of ``draft`` = 0 (tests/test_model_speculative.py).
        """
        cfg = self.config
        cache, last = self._prefill(ctx)
        progress = _Progress.start(last.shape[0], cfg.max_action_tokens, cfg.eos_id)
        speculate = draft > 0 and copy_table is not None and weight is not None
        t = drafted = accepted = passes = 0
        while True:
            token, differs = self._choose(
                self.logits_of(last), progress.consumed[:, None], progress.finished[:, None],
                cfg.max_action_tokens - t, copy_table, weight, grammar,
            )  # fmt: skip
            progress.commit(t, token[:, 0], differs[:, 0], grammar)
            if bool(progress.finished.all()) or t + 1 == cfg.max_action_tokens:
                break
            length = min(draft, cfg.max_action_tokens - 2 - t) if speculate else 0
            tokens, consumed, finished = _draft(copy_table, progress, length, grammar, cfg.eos_id)
            length = tokens.shape[1]
            hidden = self._feed(torch.cat([token, tokens], dim=1), t, cache)
            passes += 1
            kept = 0
            if length:
                kept = self._take_agreeing(
                    hidden, tokens, consumed, finished, t, progress, copy_table, weight, grammar
                )
                for layer in cache:  # the rejected drafts' keys and values
                    layer.truncate(layer.length - (length - kept))
                drafted, accepted = drafted + length, accepted + kept
            last = hidden[:, kept : kept + 1]
            t += 1 + kept
        return Decoded(progress.out, progress.share_differing(), passes, drafted, accepted)

    def _prefill(self, ctx: Context) -> tuple[list[LayerCache], torch.Tensor]:
        """Run the context into fresh caches; the hidden state (B, 1, d) at BOS."""
        cfg = self.config
        x = self.embed(ctx)
        head_dim = cfg.d_model // cfg.n_heads
        capacity = x.shape[1] + cfg.max_action_tokens
        cache = [LayerCache(x.shape[0], cfg.n_heads, capacity, head_dim) for _ in self.blocks]
        return cache, self._run(x, self.attention_mask(1, x.device), cache)[:, -1:]

    def _feed(self, tokens: torch.Tensor, t: int, cache: list[LayerCache]) -> torch.Tensor:
        """(B, L) action tokens at positions t .. t + L - 1 -> their hidden states (B, L, d)."""
        length = tokens.shape[1]
        slots = self.slot_emb.weight[BOS_SLOT + 1 + t : BOS_SLOT + 1 + t + length]
        x = self.token_emb(tokens) + slots + self.group_emb.weight[self.config.num_neighbours]
        allowed = None  # one token sees the whole cache
        if length > 1:  # the whole cache, and the new tokens causally
            seen = cache[0].length
            allowed = torch.ones(length, seen + length, dtype=torch.bool, device=x.device)
            allowed[:, seen:] = torch.ones(length, length, dtype=torch.bool).tril()
        return self._run(x, allowed, cache)

    def _choose(
        self,
        logits: torch.Tensor,
        consumed: torch.Tensor,
        finished: torch.Tensor,
        tokens_left: int | torch.Tensor,
        copy_table: torch.Tensor | None,
        weight: torch.Tensor | None,
        grammar: ActionGrammar | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy decoding's choice at (B, L) positions, each with its own decoding state
        (units consumed, finished, tokens left), and whether the network's own argmax
        differs from the copy there (False where finished or without a copy table)."""
        logits = logits.float()
        if grammar is not None:
            allowed = grammar.allowed(consumed.flatten(), _flat(tokens_left))
            logits = logits.masked_fill(~allowed.view(logits.shape), float("-inf"))
        token = logits.argmax(-1)
        differs = torch.zeros_like(finished)
        if copy_table is not None and weight is not None:
            copy = copy_table.gather(1, consumed.clamp(max=copy_table.shape[1] - 1))
            differs = (token != copy) & ~finished
            token = interpolated_probs(logits, copy, weight).argmax(-1)
        return torch.where(finished, self.config.eos_id, token), differs

    def _take_agreeing(
        self,
        hidden: torch.Tensor,
        draft: torch.Tensor,
        consumed: torch.Tensor,
        finished: torch.Tensor,
        t: int,
        progress: _Progress,
        copy_table: torch.Tensor | None,
        weight: torch.Tensor | None,
        grammar: ActionGrammar | None,
    ) -> int:
        """Greedy's choices at the (B, L) draft positions t + 1 .. t + L, from the hidden
        states of the tokens before them; commits the longest prefix every row agrees with
        and returns its length."""
        length = draft.shape[1]
        tokens_left = self.config.max_action_tokens - t - 1 - torch.arange(length)
        chosen, differs = self._choose(
            self.logits_of(hidden[:, :length]), consumed, finished,
            tokens_left.expand_as(consumed), copy_table, weight, grammar,
        )  # fmt: skip
        kept = int((chosen == draft).long().cumprod(dim=1).sum(dim=1).min())
        for i in range(kept):
            progress.commit(t + 1 + i, draft[:, i], differs[:, i], grammar)
        return kept


@dataclass
class _Progress:
    """Greedy decoding's state per row: tokens so far, units consumed, finished, and the
    counts behind differs_from_copy."""

    out: torch.Tensor
    consumed: torch.Tensor
    finished: torch.Tensor
    differs: torch.Tensor
    decoded: torch.Tensor
    eos_id: int

    @classmethod
    def start(cls, batch: int, max_tokens: int, eos_id: int) -> _Progress:
        return cls(
            torch.full((batch, max_tokens), eos_id, dtype=torch.long),
            torch.zeros(batch, dtype=torch.long),
            torch.zeros(batch, dtype=torch.bool),
            torch.zeros(batch),
            torch.zeros(batch),
            eos_id,
        )

    def commit(
        self, t: int, token: torch.Tensor, differs: torch.Tensor, grammar: ActionGrammar | None
    ) -> None:
        """Take ``token`` (B,) at position t."""
        self.differs += differs.float()
        self.decoded += (~self.finished).float()
        self.out[:, t] = token
        self.finished = self.finished | (token == self.eos_id)
        self.consumed = grammar.advance(self.consumed, token) if grammar else self.consumed + 1

    def share_differing(self) -> torch.Tensor:
        return self.differs / self.decoded.clamp(min=1)


def _draft(
    copy_table: torch.Tensor | None,
    progress: _Progress,
    length: int,
    grammar: ActionGrammar | None,
    eos_id: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Up to ``length`` tokens (B, L) the copy table spells from each row's state (EOS
    once the row is finished; no further once every row is), and the units consumed and
    finished flags (B, L) before each, had the earlier ones been taken."""
    consumed, finished = progress.consumed, progress.finished
    rows = torch.arange(len(consumed))
    tokens, consumed_before, finished_before = [], [], []
    while len(tokens) < length and not bool(finished.all()):
        consumed_before.append(consumed)
        finished_before.append(finished)
        copy = copy_table[rows, consumed.clamp(max=copy_table.shape[1] - 1)]
        tokens.append(torch.where(finished, eos_id, copy))
        finished = finished | (tokens[-1] == eos_id)
        consumed = grammar.advance(consumed, tokens[-1]) if grammar else consumed + 1
    if not tokens:
        empty = torch.zeros(len(rows), 0, dtype=torch.long)
        return empty, empty, empty.bool()
    stacked = (torch.stack(x, dim=1) for x in (tokens, consumed_before, finished_before))
    return tuple(stacked)  # type: ignore[return-value]


def _flat(tokens_left: int | torch.Tensor) -> int | torch.Tensor:
    return tokens_left.flatten() if isinstance(tokens_left, torch.Tensor) else tokens_left


def _rows(ctx: Context, keep: torch.Tensor) -> Context:
    """The contexts of the rows where ``keep`` (B,) is True."""
    return Context(
        **{name: None if value is None else value[keep] for name, value in vars(ctx).items()}
    )


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding | nn.EmbeddingBag):
        nn.init.normal_(module.weight, std=0.02)
