"""What may be decoded next: FAST's length grammar and the neighbour's aligned copy.

A FAST token stands for one or more quantised DCT coefficients, and a chunk is exactly
``total`` = horizon x dim of them. Two things follow from counting coefficients instead
of tokens while decoding:

* **Length grammar.** After ``consumed`` coefficients, a token is allowed only if it fits
  in what is left (and what is left after it can still be spelled in the tokens that
  remain); EOS is allowed exactly when the chunk is complete. Greedy decoding then always
  yields a well-formed chunk instead of one the decoder must pad or truncate.
* **Aligned copy.** RICL's interpolation layer mixes in "the neighbour's token at this
  point". BPE cuts two similar chunks at different places, so the neighbour's t-th token
  usually stands for other coefficients than the query's t-th. The copy table instead
  gives, for every coefficient offset k, the first token of the neighbour's coefficients
  from k on (``FastTokenizer.next_token_table``): the copied token always continues the
  neighbour's chunk at the coefficient the decoder has reached.

Without a grammar (``None``) every token counts as one unit, which is the index-aligned
layer of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from model.fast import FastTokenizer
from model.model import RiclConfig


@dataclass(frozen=True)
class ActionGrammar:
    lengths: torch.Tensor  # (vocab_size,) coefficients per id; EOS 0; BOS/PAD never allowed
    total: int  # coefficients in a whole chunk
    fewest: torch.Tensor  # (total + 1,) fewest tokens that spell r coefficients (lengths only)
    eos_id: int
    # (total + 1, max tokens + 1, vocab_size): allowed() for every state, precomputed
    masks: torch.Tensor | None = None

    @classmethod
    def for_tokenizer(cls, tokenizer: FastTokenizer, config: RiclConfig) -> ActionGrammar:
        action_lengths = tokenizer.token_lengths()
        if len(action_lengths) > config.action_vocab:
            raise ValueError(
                f"the tokenizer has {len(action_lengths)} tokens, the model {config.action_vocab}"
            )
        total = tokenizer.horizon * tokenizer.dim
        never = total + 1  # longer than any chunk: BOS, PAD and unused ids are never allowed
        lengths = torch.full((config.vocab_size,), never, dtype=torch.long)
        lengths[: len(action_lengths)] = torch.from_numpy(action_lengths)
        lengths[config.eos_id] = 0
        grammar = cls(lengths, total, fewest_tokens(action_lengths, total), config.eos_id)
        return grammar.precomputed(config.max_action_tokens)

    def precomputed(self, max_tokens: int) -> ActionGrammar:
        """The same grammar with every mask up to ``max_tokens`` tokens left in one table
        (~11 MB at the default size), so a decode step looks its mask up."""
        consumed = torch.arange(self.total + 1)
        masks = [self._compute(consumed, left) for left in range(max_tokens + 1)]
        return replace(self, masks=torch.stack(masks, dim=1))

    def allowed(self, consumed: torch.Tensor, tokens_left: int | torch.Tensor) -> torch.Tensor:
        """(B,) coefficients decoded so far -> (B, vocab) may-come-next mask.

        ``tokens_left`` (an int, or one per row) counts this position and every later one,
        the final EOS included."""
        left = torch.as_tensor(tokens_left)
        if (
            self.masks is not None
            and int(left.min()) >= 0
            and int(left.max()) < self.masks.shape[1]
        ):
            # consumed > total allows only EOS, as consumed == total does
            return self.masks[consumed.clamp(0, self.total), left]
        return self._compute(consumed, left)

    def _compute(self, consumed: torch.Tensor, tokens_left: int | torch.Tensor) -> torch.Tensor:
        remaining = (self.total - consumed)[:, None]
        after = remaining - self.lengths[None]
        left = torch.as_tensor(tokens_left).reshape(-1, 1)
        spellable = self.fewest[after.clamp(0, self.total)] <= left - 2  # then EOS
        ok = (self.lengths[None] > 0) & (after >= 0) & spellable
        ok[:, self.eos_id] = remaining[:, 0] == 0
        stuck = ~ok.any(-1)  # cannot finish in the tokens left: end here, the decoder pads
        ok[stuck, self.eos_id] = True
        return ok

    def advance(self, consumed: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        return consumed + self.lengths[token]  # EOS counts 0; BOS/PAD are never taken


def fewest_tokens(lengths: np.ndarray, total: int) -> torch.Tensor:
    """Entry r: the fewest tokens whose lengths add up to r (a coin-change table)."""
    unreachable = total + 2
    fewest = [0] + [unreachable] * total
    usable = sorted({int(n) for n in lengths if 0 < n <= total})
    for r in range(1, total + 1):
        fewest[r] = min((fewest[r - n] + 1 for n in usable if n <= r), default=unreachable)
    return torch.tensor(fewest, dtype=torch.long)


def copy_table(tokenizer: FastTokenizer, neighbour: list[int], eos_id: int) -> np.ndarray:
    """(total + 1,) the neighbour's next token at every coefficient offset; EOS at the end."""
    table = tokenizer.next_token_table(tokenizer.ids_to_integers(neighbour))
    return np.where(table < 0, eos_id, table)


def aligned_copies(
    tokenizer: FastTokenizer, neighbour: list[int], query: list[int], eos_id: int
) -> list[int]:
    """For each of the query's tokens and its final EOS: the copy the layer offers there."""
    table = copy_table(tokenizer, neighbour, eos_id)
    lengths = tokenizer.token_lengths()
    offsets = np.concatenate([[0], np.cumsum(lengths[np.asarray(query, dtype=np.int64)])])
    return table[np.minimum(offsets, len(table) - 1)].tolist()
