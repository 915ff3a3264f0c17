"""FAST's length grammar and the coefficient-aligned copy of the interpolation layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from doubles import random_context
from test_model_fast import smooth_chunks

from model.batch import pad_tokens
from model.decoding import ActionGrammar, aligned_copies, copy_table, fewest_tokens
from model.fast import FastTokenizer
from model.model import RiclConfig, RiclTransformer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HORIZON, DIM = 6, 3


def small_tokenizer() -> FastTokenizer:
    return FastTokenizer.fit(smooth_chunks(300, HORIZON, DIM), scale=10.0, vocab_size=160)


def small_config(tokenizer: FastTokenizer, neighbours: int = 1) -> RiclConfig:
    return RiclConfig(
        num_neighbours=neighbours,
        image_size=16,
        conv_width=16,
        keypoints=4,
        horizon=HORIZON,
        action_dim=DIM,
        prompt_dim=6,
        action_vocab=tokenizer.vocab_size,
        max_action_tokens=HORIZON * DIM + 1,
        d_model=32,
        n_layers=2,
        n_heads=4,
    )


@pytest.fixture(scope="module")
def tokenizer() -> FastTokenizer:
    return small_tokenizer()


@pytest.fixture(scope="module")
def config(tokenizer: FastTokenizer) -> RiclConfig:
    return small_config(tokenizer)


def untrained(config: RiclConfig, seed: int) -> tuple[RiclTransformer, np.random.Generator]:
    torch.manual_seed(seed)
    return RiclTransformer(config).eval(), np.random.default_rng(seed)


def test_following_the_table_spells_the_neighbour(tokenizer: FastTokenizer) -> None:
    lengths = tokenizer.token_lengths()
    for chunk in smooth_chunks(20, HORIZON, DIM, seed=3):
        integers = tokenizer.integers(chunk)
        assert np.array_equal(tokenizer.ids_to_integers(tokenizer.encode(chunk)), integers)
        table = tokenizer.next_token_table(integers)
        assert table[-1] == -1 and len(table) == len(integers) + 1
        for k in range(len(integers)):  # from any offset, the copy continues the neighbour
            piece = tokenizer.ids_to_integers([int(table[k])])
            assert np.array_equal(piece, integers[k : k + lengths[table[k]]])


def test_aligned_copies_follow_the_query_offsets(tokenizer: FastTokenizer) -> None:
    a, b = smooth_chunks(2, HORIZON, DIM, seed=4)
    query, neighbour = tokenizer.encode(a), tokenizer.encode(b)
    eos = 999
    copies = aligned_copies(tokenizer, neighbour, query, eos)
    table = copy_table(tokenizer, neighbour, eos)
    offsets = np.cumsum([0, *tokenizer.token_lengths()[query]])
    assert copies == table[offsets].tolist()
    assert copies[-1] == eos  # the query's chunk is complete: the neighbour's too


def test_grammar_masks(tokenizer: FastTokenizer, config: RiclConfig) -> None:
    grammar = ActionGrammar.for_tokenizer(tokenizer, config)
    lengths = grammar.lengths
    consumed = torch.tensor([0, grammar.total - 1, grammar.total])
    ok = grammar.allowed(consumed, tokens_left=5)
    assert not ok[0, config.eos_id] and not ok[1, config.eos_id] and ok[2, config.eos_id]
    assert ok[2].sum() == 1  # a complete chunk may only end
    assert ok[1, : config.action_vocab].sum() == (lengths[: config.action_vocab] == 1).sum()
    assert not ok[:, config.bos_id].any() and not ok[:, config.pad_id].any()
    # with 2 positions left (one token + EOS), only a token that completes the chunk fits
    tight = grammar.allowed(torch.tensor([grammar.total - 3]), tokens_left=2)[0]
    assert set(lengths[tight.nonzero()[:, 0]].tolist()) == {3}
    # 3 positions left: two tokens of any lengths that add up to what remains
    left = grammar.total - 5
    wider = grammar.allowed(torch.tensor([left]), tokens_left=3)[0]
    for token in wider.nonzero()[:, 0].tolist():
        assert int(grammar.fewest[grammar.total - left - lengths[token]]) <= 1


def test_fewest_tokens_is_the_coin_change_table() -> None:
    fewest = fewest_tokens(np.array([1, 4, 5, 0]), 8).tolist()
    assert fewest == [0, 1, 2, 3, 1, 1, 2, 3, 2]  # 8 = 4 + 4, 7 = 5 + 1 + 1


def test_an_untrained_model_decodes_whole_chunks_only_under_the_grammar(
    tokenizer: FastTokenizer, config: RiclConfig
) -> None:
    model, rng = untrained(config, seed=0)
    context = random_context(config, rng, 6)
    grammar = ActionGrammar.for_tokenizer(tokenizer, config)

    def decoded_ok(rows: torch.Tensor) -> list[bool]:
        out = []
        for row in rows.tolist():
            if config.eos_id not in row:
                out.append(False)
                continue
            ids = row[: row.index(config.eos_id)]
            out.append(tokenizer.decode(ids).ok)
        return out

    free = model.generate(context).tokens
    assert not all(decoded_ok(free))  # the test can fail: unconstrained, it is malformed
    constrained = model.generate(context, grammar=grammar).tokens
    assert all(decoded_ok(constrained))


def test_full_weight_copies_the_neighbours_chunk(
    tokenizer: FastTokenizer, config: RiclConfig
) -> None:
    model, rng = untrained(config, seed=1)
    chunks = smooth_chunks(3, HORIZON, DIM, seed=6)
    tables = [copy_table(tokenizer, tokenizer.encode(c), config.eos_id).tolist() for c in chunks]
    copies = pad_tokens(tables, max(len(t) for t in tables), config.eos_id)
    grammar = ActionGrammar.for_tokenizer(tokenizer, config)
    out = model.generate(random_context(config, rng, 3), copies, torch.ones(3), grammar).tokens
    for row, chunk in zip(out.tolist(), chunks, strict=True):
        ids = row[: row.index(config.eos_id)]
        assert np.array_equal(tokenizer.ids_to_integers(ids), tokenizer.integers(chunk))
