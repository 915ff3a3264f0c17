"""The transformer, its attention layout, KV-cache decoding and the interpolation layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.batch import Sample, collate
from model.interpolation import (
    interpolated_nll,
    interpolation_weight,
    interpolation_weight_torch,
)
from model.model import RiclConfig, RiclTransformer
from model.train import compute_loss

K = 2
CONFIG = RiclConfig(
    num_neighbours=K,
    image_tokens=4,
    image_token_dim=8,
    prompt_encoder="minilm",
    prompt_dim=6,
    action_vocab=40,
    max_action_tokens=12,
    d_model=32,
    n_layers=2,
    n_heads=4,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_sample(rng: np.random.Generator, query_len: int = 5, k: int = K) -> Sample:
    return Sample(
        features=rng.normal(size=(k + 1, 3, 4, 8)).astype(np.float32),
        prompts=rng.normal(size=(k + 1, 6)).astype(np.float32),
        states=rng.uniform(-1, 1, (k + 1, 8)).astype(np.float32),
        neighbour_tokens=[rng.integers(0, 40, int(rng.integers(2, 9))).tolist() for _ in range(k)],
        nearest_distance=float(rng.uniform(0, 5)),
        query_tokens=rng.integers(0, 40, query_len).tolist(),
    )


@pytest.fixture
def model() -> RiclTransformer:
    torch.manual_seed(0)
    return RiclTransformer(CONFIG).eval()


def test_weight_formula() -> None:
    assert interpolation_weight(0.0, 10.0) == pytest.approx(1.0)
    assert interpolation_weight(5.0, 10.0) == pytest.approx(np.exp(-5.0))
    assert interpolation_weight(50.0, 10.0) == pytest.approx(np.exp(-10.0))  # clipped at d_max
    torch_w = interpolation_weight_torch(torch.tensor([0.0, 5.0, 50.0]), 10.0)
    np.testing.assert_allclose(
        torch_w.numpy(), interpolation_weight([0.0, 5.0, 50.0], 10.0), rtol=1e-6
    )


def test_distance_zero_returns_the_neighbours_tokens(model: RiclTransformer) -> None:
    rng = np.random.default_rng(1)
    samples = [random_sample(rng) for _ in range(3)]
    batch = collate(samples, CONFIG, training=False)
    weight = torch.from_numpy(interpolation_weight(np.zeros(3), 7.0))
    out = model.generate(batch.context, batch.copy_tokens, weight)
    for row, sample in zip(out.tolist(), samples, strict=True):
        nearest = sample.neighbour_tokens[0]
        assert row[: len(nearest)] == nearest
        assert set(row[len(nearest) :]) == {CONFIG.eos_id}


def test_weight_zero_is_the_models_argmax(model: RiclTransformer) -> None:
    rng = np.random.default_rng(2)
    batch = collate([random_sample(rng) for _ in range(3)], CONFIG, training=False)
    alone = model.generate(batch.context)
    with_zero = model.generate(batch.context, batch.copy_tokens, torch.zeros(3))
    assert torch.equal(alone, with_zero)
    assert not torch.equal(alone, batch.copy_tokens)  # the copy really was ignored


def test_kv_cache_decoding_matches_the_full_forward(model: RiclTransformer) -> None:
    rng = np.random.default_rng(3)
    samples = [random_sample(rng) for _ in range(2)]
    generated = model.generate(collate(samples, CONFIG, training=False).context)
    for sample, row in zip(samples, generated.tolist(), strict=True):
        alone = model.generate(collate([sample], CONFIG, training=False).context)  # no padding
        assert alone[0].tolist() == row
        tokens = row[: row.index(CONFIG.eos_id)] if CONFIG.eos_id in row else row[:-1]
        sample.query_tokens = tokens
        batch = collate([sample], CONFIG, training=True)
        with torch.no_grad():
            logits = model(batch.context)
        assert logits.argmax(-1)[0].tolist() == row[: logits.shape[1]]


def test_interpolated_nll_is_minus_log_of_the_mixture() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 10)
    targets = torch.randint(0, 10, (2, 4))
    copies = targets.clone()
    copies[:, 1] = (targets[:, 1] + 1) % 10  # the neighbour disagrees at position 1
    weight = torch.tensor([0.3, 0.8])
    ignore = torch.zeros(2, 4, dtype=torch.bool)
    ignore[1, 3] = True
    loss = interpolated_nll(logits, targets, copies, weight, ignore)
    probs = logits.softmax(-1)
    manual = []
    for b in range(2):
        for t in range(4):
            if ignore[b, t]:
                continue
            p = (
                weight[b] * float(copies[b, t] == targets[b, t])
                + (1 - weight[b]) * probs[b, t, targets[b, t]]
            )
            manual.append(-torch.log(p))
    assert float(loss) == pytest.approx(float(torch.stack(manual).mean()), rel=1e-5)


def test_loss_is_on_the_query_tokens_only(model: RiclTransformer) -> None:
    """Two queries of different lengths: the batch loss is the token-weighted mean of theirs."""
    rng = np.random.default_rng(4)
    short, long = random_sample(rng, query_len=2), random_sample(rng, query_len=7)
    d_max = 5.0
    with torch.no_grad():
        per_query = [
            float(compute_loss(model, collate([s], CONFIG, training=True), d_max))
            for s in (short, long)
        ]
        both = float(compute_loss(model, collate([short, long], CONFIG, training=True), d_max))
    counts = [len(short.query_tokens) + 1, len(long.query_tokens) + 1]  # + EOS
    assert both == pytest.approx(np.average(per_query, weights=counts), rel=1e-4)
    logits = model(collate([short, long], CONFIG, training=True).context)
    assert logits.shape[1] == counts[1]  # one prediction per query input, none for neighbours


def test_padded_positions_are_masked(model: RiclTransformer) -> None:
    """What sits in PAD slots (neighbours' and the query's) changes nothing."""
    rng = np.random.default_rng(5)
    batch = collate(
        [random_sample(rng, query_len=2), random_sample(rng, query_len=6)], CONFIG, training=True
    )
    with torch.no_grad():
        before = model(batch.context)
        ctx = batch.context
        pad = CONFIG.pad_id
        # swap PAD embeddings for real tokens in place: only the validity mask keeps them out
        neighbour_pad = ctx.neighbour_actions == pad
        query_pad = ctx.query_actions == pad
        assert neighbour_pad.any() and query_pad.any()
        model.token_emb.weight[pad] = torch.randn(CONFIG.d_model) * 10
        after = model(ctx)
    real = ~batch.ignore
    torch.testing.assert_close(before[real], after[real])


def test_neighbours_do_not_see_the_query(model: RiclTransformer) -> None:
    """Causal across groups: changing the query leaves every retrieved group's states alone."""
    rng = np.random.default_rng(6)
    batch = collate([random_sample(rng)], CONFIG, training=True)
    ctx = batch.context
    _, valid, group, slot = model.embed(ctx)
    allowed = model.attention_mask(valid, group, slot)[0]
    query = group == K
    assert not allowed[~query][:, query].any()
    prefix = slot < 5
    in_query_prefix = query & prefix
    assert allowed[in_query_prefix][:, in_query_prefix].all()  # bidirectional prefix
    actions = query & ~prefix
    rows = allowed[actions][:, actions]
    assert torch.equal(rows, torch.tril(torch.ones_like(rows)))  # causal over actions
