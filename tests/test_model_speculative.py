"""Speculative decoding with the neighbour's copy table as the draft: the same tokens
and the same differs_from_copy as plain greedy decoding, whatever the weight."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from doubles import random_context
from test_model_decoding import DIM, HORIZON, small_config, small_tokenizer
from test_model_fast import smooth_chunks

from model.batch import pad_tokens
from model.decoding import ActionGrammar, copy_table
from model.fast import FastTokenizer
from model.model import LayerCache, RiclConfig, RiclTransformer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# Weights on both sides of the regimes: w >= 0.5 always takes the copy; for these small
# networks the contest is close around w ~ 0.01-0.05 (their softmax is spread thin).
WEIGHTS = (0.0, 1e-3, 0.005, 0.01, 0.02, 0.05, 0.1, 0.3, 0.49, 0.5, 0.51, 0.9, 1.0)


@pytest.fixture(scope="module")
def tokenizer() -> FastTokenizer:
    return small_tokenizer()


def peaked_model(config: RiclConfig, seed: int) -> RiclTransformer:
    """An untrained network whose token distribution is not near-uniform, so its own
    argmax sometimes agrees with the copy and sometimes wins against it."""
    torch.manual_seed(seed)
    model = RiclTransformer(config).eval()
    with torch.no_grad():
        model.token_emb.weight.mul_(15.0)
    return model


def tables_for(
    tokenizer: FastTokenizer,
    config: RiclConfig,
    rng: np.random.Generator,
    batch: int,
    grammar: bool,
) -> torch.Tensor:
    chunks = smooth_chunks(batch, HORIZON, DIM, seed=int(rng.integers(1 << 30)))
    if grammar:  # aligned by coefficient, as the server decodes
        rows = [copy_table(tokenizer, tokenizer.encode(c), config.eos_id).tolist() for c in chunks]
    else:  # one unit per token: the paper's index-aligned copy
        rows = [[*tokenizer.encode(c), config.eos_id] for c in chunks]
    return pad_tokens(rows, max(len(r) for r in rows), config.eos_id)


@pytest.mark.parametrize("use_grammar", [True, False])
def test_speculative_decoding_equals_greedy(tokenizer: FastTokenizer, use_grammar: bool) -> None:
    drafted = accepted = 0
    regimes = set()
    for trial in range(16):
        rng = np.random.default_rng(trial)
        config = small_config(tokenizer, neighbours=1 + trial % 2)
        model = peaked_model(config, seed=trial % 4)
        grammar = ActionGrammar.for_tokenizer(tokenizer, config) if use_grammar else None
        batch = 1 + trial % 5
        context = random_context(config, rng, batch)
        tables = tables_for(tokenizer, config, rng, batch, use_grammar)
        weight = torch.tensor(rng.choice(WEIGHTS, batch), dtype=torch.float32)
        plain = model.generate(context, tables, weight, grammar)
        for draft in (1, 4, 64):
            fast = model.generate(context, tables, weight, grammar, draft=draft)
            assert torch.equal(fast.tokens, plain.tokens), (trial, draft)
            assert torch.equal(fast.differs_from_copy, plain.differs_from_copy), (trial, draft)
            drafted, accepted = drafted + fast.drafted, accepted + fast.accepted
        lengths = (plain.tokens != config.eos_id).sum(dim=1)
        regimes.add(bool(lengths.min() < lengths.max()))  # rows that finish at different times
    assert 0 < accepted < drafted  # drafts were both kept and rejected
    assert regimes == {True, False}


def test_a_full_weight_decodes_in_one_pass(tokenizer: FastTokenizer) -> None:
    config = small_config(tokenizer, neighbours=1)
    model = peaked_model(config, seed=0)
    grammar = ActionGrammar.for_tokenizer(tokenizer, config)
    rng = np.random.default_rng(0)
    context, tables = random_context(config, rng, 3), tables_for(tokenizer, config, rng, 3, True)
    weight = torch.full((3,), 0.6)
    plain = model.generate(context, tables, weight, grammar)
    fast = model.generate(context, tables, weight, grammar, draft=config.max_action_tokens)
    assert torch.equal(fast.tokens, plain.tokens)
    assert fast.accepted == fast.drafted and fast.passes == 1
    assert plain.passes == int((plain.tokens != config.eos_id).sum(1).max())


def test_without_a_copy_table_the_draft_is_ignored(tokenizer: FastTokenizer) -> None:
    config = small_config(tokenizer, neighbours=0)
    model = peaked_model(config, seed=1)
    context = random_context(config, np.random.default_rng(1), 2)
    plain, fast = model.generate(context), model.generate(context, draft=8)
    assert torch.equal(plain.tokens, fast.tokens) and fast.drafted == 0


def test_truncate_forgets_the_last_positions() -> None:
    cache = LayerCache(batch=1, heads=1, capacity=4, head_dim=2)
    cache.append(torch.zeros(1, 1, 3, 2), torch.zeros(1, 1, 3, 2))
    cache.truncate(1)
    k, _ = cache.append(torch.ones(1, 1, 1, 2), torch.ones(1, 1, 1, 2))
    assert cache.length == 2 and k[0, 0, :, 0].tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="truncate"):
        cache.truncate(3)


def test_precomputed_masks_equal_computed_ones(tokenizer: FastTokenizer) -> None:
    config = small_config(tokenizer, neighbours=1)
    grammar = ActionGrammar.for_tokenizer(tokenizer, config)
    assert grammar.masks is not None
    consumed = torch.arange(grammar.total + 3)  # past the total too
    for left in (1, 2, 5, config.max_action_tokens):
        assert torch.equal(grammar.allowed(consumed, left), grammar._compute(consumed, left))
    left = torch.randint(1, config.max_action_tokens + 1, (len(consumed),))
    assert torch.equal(grammar.allowed(consumed, left), grammar._compute(consumed, left))
