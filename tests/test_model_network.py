"""The network: front end, attention layout, both heads, KV-cache decoding, interpolation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from doubles import random_context

from model.batch import Batch, pad_tokens
from model.interpolation import (
    interpolated_nll,
    interpolation_weight,
    interpolation_weight_torch,
)
from model.model import BOS_SLOT, RiclConfig, RiclTransformer
from model.relative import NEAREST_BIAS
from model.train import TrainConfig, compute_loss, transfer_weights
from model.vision import SHIFT_PIXELS, SpatialSoftmax, random_shift, resize_frames

K = 2
CONFIG = RiclConfig(
    num_neighbours=K,
    image_size=16,
    conv_width=16,
    keypoints=4,
    prompt_encoder="minilm",
    prompt_dim=6,
    action_vocab=40,
    max_action_tokens=12,
    d_model=32,
    n_layers=2,
    n_heads=4,
)
FP32 = TrainConfig(bf16=False)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_batch(
    rng: np.random.Generator, lengths: list[int], config: RiclConfig = CONFIG
) -> Batch:
    """Random contexts whose queries have the given numbers of action tokens (+ EOS)."""
    targets = [[*rng.integers(0, config.action_vocab, n).tolist(), config.eos_id] for n in lengths]
    context = random_context(config, rng, len(lengths), [t[:-1] for t in targets])
    padded = pad_tokens(targets, context.query_actions.shape[1], config.pad_id)
    return Batch(
        context,
        padded,
        padded == config.pad_id,
        torch.from_numpy(rng.integers(0, config.action_vocab, padded.shape)),
        torch.from_numpy(rng.uniform(0, 5, len(lengths)).astype(np.float32)),
        torch.from_numpy(rng.uniform(-1, 1, (len(lengths), 15, 8)).astype(np.float32)),
    )


def just_bos(batch: Batch) -> Batch:
    batch.context.query_actions = batch.context.query_actions[:, :1]
    return batch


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


def test_spatial_softmax_finds_the_peak() -> None:
    maps = torch.zeros(1, 2, 5, 5)
    maps[0, 0, 4, 0] = 50.0  # bottom left
    maps[0, 1, 0, 3] = 50.0  # top, right of centre
    xy = SpatialSoftmax()(maps)[0].detach()
    np.testing.assert_allclose(xy.numpy(), [-1.0, 0.5, 1.0, -1.0], atol=1e-3)  # x1 x2 y1 y2


def test_random_shift_moves_images_by_at_most_the_pad() -> None:
    images = torch.zeros(3, 2, 16, 16, 3, dtype=torch.uint8)
    images[:, :, 8, 8] = 255
    shifted = random_shift(images, torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape and shifted.dtype == torch.uint8
    for image in shifted.reshape(-1, 16, 16, 3):
        ys, xs = np.nonzero(image[..., 0].numpy())
        assert len(ys) == 1
        assert abs(ys[0] - 8) <= SHIFT_PIXELS and abs(xs[0] - 8) <= SHIFT_PIXELS
    again = random_shift(images, torch.Generator().manual_seed(0))
    assert torch.equal(shifted, again)  # seeded: training is reproducible


def test_resize_frames_keeps_the_aspect_and_pads() -> None:
    frames = np.full((2, 20, 40, 3), 200, dtype=np.uint8)
    out = resize_frames(frames, 16)
    assert out.shape == (2, 16, 16, 3)
    assert (out[:, :4] == 0).all() and (out[:, 12:] == 0).all()  # 8 rows of image, centred
    assert (out[:, 4:12] == 200).all()


def test_distance_zero_returns_the_neighbours_tokens(model: RiclTransformer) -> None:
    rng = np.random.default_rng(1)
    batch = just_bos(random_batch(rng, [4, 4, 4]))
    table = torch.from_numpy(rng.integers(0, CONFIG.action_vocab, (3, CONFIG.max_action_tokens)))
    table[:, 6] = CONFIG.eos_id  # the neighbour's chunk ends after 6 tokens
    out = model.generate(batch.context, table, torch.ones(3))
    for row, copy in zip(out.tokens.tolist(), table.tolist(), strict=True):
        assert row[:6] == copy[:6]
        assert set(row[6:]) == {CONFIG.eos_id}
    assert float(out.differs_from_copy.max()) <= 1.0


def test_weight_zero_is_the_models_argmax(model: RiclTransformer) -> None:
    rng = np.random.default_rng(2)
    batch = just_bos(random_batch(rng, [3, 3, 3]))
    table = torch.from_numpy(rng.integers(0, CONFIG.action_vocab, (3, CONFIG.max_action_tokens)))
    alone = model.generate(batch.context)
    with_zero = model.generate(batch.context, table, torch.zeros(3))
    assert torch.equal(alone.tokens, with_zero.tokens)
    assert float(with_zero.differs_from_copy.min()) > 0  # the network disagreed with the copy


def test_kv_cache_decoding_matches_the_full_forward(model: RiclTransformer) -> None:
    rng = np.random.default_rng(3)
    batch = just_bos(random_batch(rng, [1, 1]))
    generated = model.generate(batch.context).tokens
    for i, row in enumerate(generated.tolist()):
        tokens = row[: row.index(CONFIG.eos_id)] if CONFIG.eos_id in row else row[:-1]
        ctx = batch.context
        one = type(ctx)(
            ctx.query_images[i : i + 1],
            ctx.neighbour_features[i : i + 1],
            ctx.prompts[i : i + 1],
            ctx.states[i : i + 1],
            ctx.neighbour_chunks[i : i + 1],
            torch.tensor([[CONFIG.bos_id, *tokens]]),
        )
        with torch.no_grad():
            logits, _ = model(one)
        assert logits.argmax(-1)[0].tolist() == row[: logits.shape[1]]


def test_the_chunk_head_reads_bos_and_not_the_tokens_after_it(model: RiclTransformer) -> None:
    rng = np.random.default_rng(4)
    batch = random_batch(rng, [6])
    with torch.no_grad():
        _, chunk = model(batch.context)
        batch.context.query_actions[0, 1:] = (batch.context.query_actions[0, 1:] + 1) % 40
        _, chunk_other_tokens = model(batch.context)
        alone = model.predict_chunk(just_bos(batch).context)
    torch.testing.assert_close(chunk, chunk_other_tokens)
    torch.testing.assert_close(chunk, alone)
    assert chunk.shape == (1, 15, 8)


def test_the_query_reads_its_neighbours(model: RiclTransformer) -> None:
    rng = np.random.default_rng(5)
    batch = just_bos(random_batch(rng, [1]))
    with torch.no_grad():
        before = model.predict_chunk(batch.context)
        batch.context.neighbour_features[0, 1] += 1.0  # the second neighbour's images
        after_features = model.predict_chunk(batch.context)
        batch.context.neighbour_chunks[0, 0] *= -1  # the nearest neighbour's actions
        after_chunk = model.predict_chunk(batch.context)
    assert not torch.allclose(before, after_features)
    assert not torch.allclose(after_features, after_chunk)


def test_attention_layout(model: RiclTransformer) -> None:
    allowed = model.attention_mask(query_len=4, device=torch.device("cpu"))
    _, slot = model._positions(4, torch.device("cpu"))
    action = slot >= BOS_SLOT
    assert allowed[~action][:, ~action].all()  # the whole prefix is bidirectional
    assert not allowed[~action][:, action].any()  # no prefix token sees an action token
    rows = allowed[action][:, action]
    assert torch.equal(rows, torch.tril(torch.ones_like(rows)))  # causal over actions
    assert allowed[action][:, ~action].all()  # actions see every group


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


def test_token_loss_is_on_the_query_tokens_only(model: RiclTransformer) -> None:
    """Two queries of different lengths: the batch NLL is the token-weighted mean of theirs."""
    rng = np.random.default_rng(6)
    both = random_batch(rng, [2, 7])
    tokens_only = TrainConfig(bf16=False, heads="tokens")

    def one(i: int) -> Batch:
        ctx = both.context
        length = int((~both.ignore[i]).sum())
        return Batch(
            type(ctx)(
                ctx.query_images[i : i + 1],
                ctx.neighbour_features[i : i + 1],
                ctx.prompts[i : i + 1],
                ctx.states[i : i + 1],
                ctx.neighbour_chunks[i : i + 1],
                ctx.query_actions[i : i + 1, :length],
            ),
            both.targets[i : i + 1, :length],
            both.ignore[i : i + 1, :length],
            both.copy_tokens[i : i + 1, :length],
            both.distance[i : i + 1],
            both.target_chunks[i : i + 1],
        )

    with torch.no_grad():
        per_query = [float(compute_loss(model, one(i), 5.0, tokens_only)[0]) for i in (0, 1)]
        total = float(compute_loss(model, both, 5.0, tokens_only)[0])
    assert total == pytest.approx(np.average(per_query, weights=[3, 8]), rel=1e-4)


def test_the_chunk_loss_is_l1_of_the_interpolated_chunk(model: RiclTransformer) -> None:
    rng = np.random.default_rng(7)
    batch = random_batch(rng, [3, 3])
    chunk_only = TrainConfig(bf16=False, heads="chunk", chunk_loss_weight=1.0)
    with torch.no_grad():
        loss, parts = compute_loss(model, batch, 5.0, chunk_only)
        _, chunk = model(batch.context)
    w = interpolation_weight_torch(batch.distance, 5.0, CONFIG.interpolation_lambda)[:, None, None]
    mixed = w * batch.context.neighbour_chunks[:, 0] + (1 - w) * chunk
    assert float(loss) == pytest.approx(float((mixed - batch.target_chunks).abs().mean()), rel=1e-5)
    assert set(parts) == {"chunk_l1"}


def test_a_base_network_primes_a_ricl_one() -> None:
    torch.manual_seed(0)
    base = RiclTransformer(RiclConfig(**{**CONFIG.__dict__, "num_neighbours": 0}))
    ricl = RiclTransformer(CONFIG)
    copied = transfer_weights(base, ricl)
    assert "front_end.encoders.0.body.0.weight" in copied and "blocks.1.mlp.0.weight" in copied
    torch.testing.assert_close(ricl.blocks[0].attn.qkv.weight, base.blocks[0].attn.qkv.weight)
    torch.testing.assert_close(ricl.group_emb.weight[-1], base.group_emb.weight[0])


RESIDUAL = RiclConfig(**{**CONFIG.__dict__, "chunk_residual": True})


def test_a_residual_chunk_head_adds_its_correction_to_the_nearest_neighbours_chunk() -> None:
    torch.manual_seed(0)
    residual = RiclTransformer(RESIDUAL)
    plain = RiclTransformer(CONFIG)
    plain.load_state_dict(residual.state_dict())
    batch = just_bos(random_batch(np.random.default_rng(8), [1, 1]))
    with torch.no_grad():
        corrected = residual.predict_chunk(batch.context)
        _, from_forward = residual(batch.context)
        correction = plain.predict_chunk(batch.context)
    nearest = batch.context.neighbour_chunks[:, 0]
    torch.testing.assert_close(corrected, correction + nearest)
    torch.testing.assert_close(from_forward, corrected)
    assert correction.abs().max() > 0  # a random head's correction is not zero


def test_a_zeroed_residual_head_replays_the_nearest_neighbour_whatever_else_it_reads() -> None:
    torch.manual_seed(0)
    residual = RiclTransformer(RESIDUAL)
    residual.zero_chunk_correction()
    batch = just_bos(random_batch(np.random.default_rng(9), [1, 1]))
    batch.context.neighbour_features += 3.0
    with torch.no_grad():
        chunk = residual.predict_chunk(batch.context)
    torch.testing.assert_close(chunk, batch.context.neighbour_chunks[:, 0].float())


def test_a_residual_head_needs_retrieved_neighbours() -> None:
    with pytest.raises(ValueError, match="needs neighbours"):
        RiclTransformer(RiclConfig(**{**RESIDUAL.__dict__, "num_neighbours": 0}))


RELATIVE = RiclConfig(**{**CONFIG.__dict__, "chunk_head": "relative"})


def test_a_relative_head_starts_near_the_nearest_neighbours_chunk_and_forward_serves_it() -> None:
    torch.manual_seed(0)
    relative = RiclTransformer(RELATIVE).eval()
    batch = just_bos(random_batch(np.random.default_rng(10), [1, 1]))
    with torch.no_grad():
        chunk = relative.predict_chunk(batch.context)
        _, from_forward = relative(batch.context)
    torch.testing.assert_close(from_forward, chunk)
    chunks = batch.context.neighbour_chunks.float()
    logits = torch.zeros(K)
    logits[0] = NEAREST_BIAS
    mix = logits.softmax(0)
    expected = (mix[None, :, None, None] * chunks).sum(1)  # zero correction: the biased mix
    torch.testing.assert_close(chunk, expected)


def test_a_relative_head_reads_differences_not_the_prompt_or_the_scene_itself() -> None:
    torch.manual_seed(0)
    relative = RiclTransformer(RELATIVE).eval()
    for p in relative.relative_head.out[-1].parameters():  # a trained head is not zero
        torch.nn.init.normal_(p, std=0.5)
    batch = just_bos(random_batch(np.random.default_rng(11), [1, 1]))
    ctx = batch.context
    ctx.query_features = relative.encode_images(ctx.query_images).detach()
    with torch.no_grad():
        before = relative.predict_chunk(ctx)
        ctx.prompts = torch.randn_like(ctx.prompts)  # another task's words
        ctx.states = ctx.states + 0.4  # every state moved alike
        ctx.neighbour_features = ctx.neighbour_features + 2.0  # the scene shifted alike
        ctx.query_features = ctx.query_features + 2.0
        unchanged = relative.predict_chunk(ctx)
        ctx.query_features[:, RELATIVE.relative_camera] += 1.0  # the query alone differs
        changed = relative.predict_chunk(ctx)
    torch.testing.assert_close(unchanged, before)
    assert (changed - before).abs().max() > 1e-3


def test_a_relative_head_needs_neighbours_and_a_known_head_name() -> None:
    with pytest.raises(ValueError, match="compares the query with neighbours"):
        RiclTransformer(RiclConfig(**{**RELATIVE.__dict__, "num_neighbours": 0}))
    with pytest.raises(ValueError, match="chunk_head must be one of"):
        RiclTransformer(RiclConfig(**{**CONFIG.__dict__, "chunk_head": "mystery"}))
