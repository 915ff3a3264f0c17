"""The RICL-VLA network: a small decoder-only transformer over retrieved groups + the query.

Context (``G = num_neighbours + 1`` groups, nearest neighbour first, query last)::

    group g: [top] [side] [wrist] [prompt] [state] [BOS] a_1 ... a_n [EOS] (retrieved groups)
    query  : [top] [side] [wrist] [prompt] [state] [BOS] -> predicts a_1 ... a_n [EOS]

One token per camera (its frozen encoder tokens flattened and projected), one for
the prompt, one for the normalised state, then FAST action tokens. Attention, as
in RICL: bidirectional within a group's prefix, causal over its action tokens,
causal across groups (a group sees every earlier group whole). Padding keys are
masked. Positions are learned: a slot embedding (prefix slot or action index)
plus a group embedding (neighbour rank, or query).

Vocabulary: FAST BPE ids ``0 .. action_vocab-1``, then PAD, BOS, EOS. The model
never predicts PAD or BOS. Loss is on the query's action tokens only. The base VLA
is this network with ``num_neighbours = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.interpolation import interpolated_probs

if TYPE_CHECKING:
    from model.decoding import ActionGrammar

PREFIX_SLOTS = 5  # 3 cameras, prompt, state


@dataclass
class RiclConfig:
    num_neighbours: int = 4  # retrieved groups in context; 0 = the base VLA
    cameras: int = 3
    image_tokens: int = 4  # encoder tokens per image (flattened into one context token)
    image_token_dim: int = 1280
    state_dim: int = 8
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


@dataclass
class Context:
    """One batch of contexts; G = num_neighbours + 1 groups, the query last."""

    images: torch.Tensor  # (B, G, cameras, image_tokens, image_token_dim) float
    prompts: torch.Tensor  # (B, G, prompt_dim) float, or (B, G, words) long for "learned"
    states: torch.Tensor  # (B, G, state_dim) float, normalised
    neighbour_actions: torch.Tensor  # (B, K, La) long: BOS, tokens, EOS, PAD...
    query_actions: torch.Tensor  # (B, Lq) long: BOS, tokens so far (PAD past the end)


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


class SelfAttention(nn.Module):
    def __init__(self, config: RiclConfig) -> None:
        super().__init__()
        self.n_heads = config.n_heads
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.proj = nn.Linear(config.d_model, config.d_model)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor | None, cache: LayerCache | None = None
    ) -> torch.Tensor:
        """allowed: (B, L, T) attention mask, or None to attend to every key."""
        batch, length, width = x.shape
        q, k, v = self.qkv(x).split(width, dim=2)
        q, k, v = (t.view(batch, length, self.n_heads, -1).transpose(1, 2) for t in (q, k, v))
        if cache is not None:
            k, v = cache.append(k, v)
        mask = None if allowed is None else allowed[:, None]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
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
        self.config = config
        d = config.d_model
        self.image_proj = nn.Linear(config.image_tokens * config.image_token_dim, d)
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
        self.token_emb = nn.Embedding(config.vocab_size, d)
        self.slot_emb = nn.Embedding(PREFIX_SLOTS + config.max_action_tokens + 1, d)
        self.group_emb = nn.Embedding(config.num_neighbours + 1, d)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, config.vocab_size, bias=False)
        self.head.weight = self.token_emb.weight  # tied, as in nanoGPT
        never = torch.zeros(config.vocab_size)
        never[[config.pad_id, config.bos_id]] = float("-inf")
        self.register_buffer("never_predicted", never, persistent=False)
        self.apply(_init_weights)
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") and "blocks" in name:  # residual projections
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * config.n_layers))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- context embedding -----------------------------------------------------

    def _prefix(
        self, images: torch.Tensor, prompts: torch.Tensor, states: torch.Tensor
    ) -> torch.Tensor:
        """(B, G, ...) inputs -> (B, G, PREFIX_SLOTS, d) tokens."""
        batch, groups = images.shape[:2]
        cams = self.image_proj(images.reshape(batch, groups, self.config.cameras, -1).float())
        cams = cams + self.camera_emb
        if self.config.prompt_encoder == "learned":
            prompt = self.prompt_proj(prompts.reshape(batch * groups, -1))
            prompt = prompt.view(batch, groups, 1, -1)
        else:
            prompt = self.prompt_proj(prompts.float())[:, :, None]
        state = self.state_proj(states.float())[:, :, None]
        return torch.cat([cams, prompt, state], dim=2)

    def _layout(
        self,
        neighbour_len: int,
        query_len: int,
        device: torch.device,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per position of the flattened context: group id, slot id, is-action flag."""
        k = self.config.num_neighbours
        group_len = PREFIX_SLOTS + neighbour_len
        groups = [torch.full((group_len,), g) for g in range(k)]
        groups.append(torch.full((PREFIX_SLOTS + query_len,), k))
        slots = [torch.arange(group_len)] * k + [torch.arange(PREFIX_SLOTS + query_len)]
        group = torch.cat(groups).to(device)
        slot = torch.cat(slots).to(device)
        return group, slot, slot >= PREFIX_SLOTS

    def embed(self, ctx: Context) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Context -> (x (B, T, d), valid (B, T), group (T,), slot (T,))."""
        k, cfg = self.config.num_neighbours, self.config
        prefix = self._prefix(ctx.images, ctx.prompts, ctx.states)  # (B, G, 5, d)
        batch = prefix.shape[0]
        neighbour_len = ctx.neighbour_actions.shape[-1] if k else 0
        query_len = ctx.query_actions.shape[-1]
        if query_len > cfg.max_action_tokens or neighbour_len > cfg.max_action_tokens + 1:
            raise ValueError(
                f"action sequences longer than max_action_tokens "
                f"({cfg.max_action_tokens}): {query_len}, {neighbour_len}"
            )
        parts, valid = [], []
        for g in range(k):
            actions = ctx.neighbour_actions[:, g]
            parts += [prefix[:, g], self.token_emb(actions)]
            valid += [torch.ones(batch, PREFIX_SLOTS, dtype=torch.bool), actions != cfg.pad_id]
        parts += [prefix[:, k], self.token_emb(ctx.query_actions)]
        valid += [
            torch.ones(batch, PREFIX_SLOTS, dtype=torch.bool),
            ctx.query_actions != cfg.pad_id,
        ]
        group, slot, _ = self._layout(neighbour_len, query_len, prefix.device)
        x = torch.cat(parts, dim=1) + self.slot_emb(slot) + self.group_emb(group)
        return x, torch.cat(valid, dim=1).to(prefix.device), group, slot

    @staticmethod
    def attention_mask(
        valid: torch.Tensor,
        group: torch.Tensor,
        slot: torch.Tensor,
    ) -> torch.Tensor:
        """(B, T, T) True where query position i may attend to key position j."""
        action = slot >= PREFIX_SLOTS
        earlier_group = group[None, :] < group[:, None]
        same_group = group[None, :] == group[:, None]
        causal_in_group = ~action[None, :] | (action[:, None] & (slot[None, :] <= slot[:, None]))
        allowed = (earlier_group | (same_group & causal_in_group))[None] & valid[:, None, :]
        return allowed | torch.eye(len(group), dtype=torch.bool, device=valid.device)[None]

    # --- forward / decoding ------------------------------------------------------

    def _run(
        self, x: torch.Tensor, allowed: torch.Tensor | None, cache: list[LayerCache] | None = None
    ) -> torch.Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x, allowed, cache[i] if cache else None)
        return self.ln_f(x)

    def logits_of(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.head(hidden) + self.never_predicted

    def forward(self, ctx: Context) -> torch.Tensor:
        """Logits (B, Lq, vocab) for the query's next action tokens (one per query input)."""
        x, valid, group, slot = self.embed(ctx)
        hidden = self._run(x, self.attention_mask(valid, group, slot))
        query_len = ctx.query_actions.shape[-1]
        return self.logits_of(hidden[:, -query_len:])

    @torch.no_grad()
    def generate(
        self,
        ctx: Context,
        copy_table: torch.Tensor | None = None,
        weight: torch.Tensor | None = None,
        grammar: ActionGrammar | None = None,
    ) -> torch.Tensor:
        """Greedy decoding with a key/value cache; ``ctx.query_actions`` must be just BOS.

        copy_table (B, U): entry u is the nearest neighbour's token once u units of the
        chunk are decoded (model.decoding); weight (B,): interpolation weights; both None
        decodes the network alone. A unit is a coefficient under ``grammar``, which also
        masks tokens that would not end in a whole chunk; without it a unit is a token.
        Returns (B, max_action_tokens) token ids; everything after the first EOS is EOS.
        """
        cfg = self.config
        x, valid, group, slot = self.embed(ctx)
        batch = x.shape[0]
        if batch == 1:  # one context: drop its padding, then decoding needs no mask at all
            keep = valid[0]
            x, valid, group, slot = x[:, keep], valid[:, keep], group[keep], slot[keep]
        head_dim = cfg.d_model // cfg.n_heads
        cache = [
            LayerCache(batch, cfg.n_heads, x.shape[1] + cfg.max_action_tokens, head_dim)
            for _ in self.blocks
        ]
        last = self._run(x, self.attention_mask(valid, group, slot), cache)[:, -1:]
        out = torch.full((batch, cfg.max_action_tokens), cfg.eos_id, dtype=torch.long)
        finished = torch.zeros(batch, dtype=torch.bool)
        consumed = torch.zeros(batch, dtype=torch.long)
        rows = torch.arange(batch)
        query_slot = PREFIX_SLOTS + 1  # the BOS is at slot PREFIX_SLOTS
        query_group = self.group_emb.weight[cfg.num_neighbours]
        for t in range(cfg.max_action_tokens):
            logits = self.logits_of(last[:, 0])
            if grammar is not None:
                allowed = grammar.allowed(consumed, cfg.max_action_tokens - t)
                logits = logits.masked_fill(~allowed, float("-inf"))
            if copy_table is not None and weight is not None:
                copy = copy_table[rows, consumed.clamp(max=copy_table.shape[1] - 1)]
                token = interpolated_probs(logits[:, None], copy[:, None], weight)[:, 0].argmax(-1)
            else:
                token = logits.argmax(-1)
            token = torch.where(finished, torch.full_like(token, cfg.eos_id), token)
            out[:, t] = token
            finished |= token == cfg.eos_id
            consumed = grammar.advance(consumed, token) if grammar is not None else consumed + 1
            if bool(finished.all()) or t + 1 == cfg.max_action_tokens:
                break
            step = self.token_emb(token) + self.slot_emb.weight[query_slot + t] + query_group
            valid = torch.cat([valid, torch.ones_like(valid[:, :1])], dim=1)
            allowed_keys = None if batch == 1 else valid[:, None, :]
            last = self._run(step[:, None], allowed_keys, cache)
        return out


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding | nn.EmbeddingBag):
        nn.init.normal_(module.weight, std=0.02)
