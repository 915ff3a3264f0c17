"""The context gate (model.gate): a relative-head RICL-VLA that serves the base's chunk where
its gate says the retrieved demos do not show the prompt's task, built and trained by
model.train_gate."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from doubles import TinyEncoder, write_synthetic_demos
from test_model_training import FAST, TINY, quick, train_config

from model import cue, gate
from model.checkpoint import Checkpoint, CheckpointMeta, load_checkpoint
from model.inference import Predictor
from model.model import Context, RiclConfig, RiclTransformer
from model.normalize import NormStats, QuantileStats
from model.train import prime
from model.train_gate import KEPT_FROM_RICL, KINDS, GateConfig, gated_checkpoint, train_gate
from retrieval_store.demo import action_chunk
from sim_client.tasks import SUITE

pytestmark = pytest.mark.usefixtures("one_torch_thread")

WORDS = 16  # a prompt vector's width in the network-level tests (MiniLM's is 384)
BASE = RiclConfig(**{**TINY.__dict__, "prompt_encoder": "minilm", "prompt_dim": WORDS,
                     "num_neighbours": 0, "interpolation": False})  # fmt: skip
CUE = RiclConfig(**{**BASE.__dict__, "num_neighbours": 3, "chunk_head": "relative",
                    "object_cue": True})  # fmt: skip
NORM = NormStats(QuantileStats([-1.0] * 8, [1.0] * 8), QuantileStats([-1.0] * 8, [1.0] * 8))


def checkpoint_of(config: RiclConfig, seed: int) -> Checkpoint:
    """A network of random weights, its front end the same for every seed (a RICL-VLA primed
    with a frozen front end has the base's)."""
    torch.manual_seed(0)
    front_end = RiclTransformer(config).front_end.state_dict()
    torch.manual_seed(seed)
    model = RiclTransformer(config).eval()
    model.front_end.load_state_dict(front_end)
    meta = CheckpointMeta(None, "tiny", "tiny", 32, config.horizon, "all-MiniLM-L6-v2")
    return Checkpoint(model, meta, NORM, None, None)  # type: ignore[arg-type]


def context(batch: int, seed: int = 0) -> Context:
    g = torch.Generator().manual_seed(seed)
    k, cfg = CUE.num_neighbours, CUE
    return Context(
        query_images=torch.randint(0, 255, (batch, 3, cfg.image_size, cfg.image_size, 3),
                                   generator=g, dtype=torch.uint8),
        neighbour_features=torch.randn(batch, k, 3, cfg.feature_dim, generator=g),
        prompts=torch.randn(batch, k + 1, WORDS, generator=g),
        states=torch.rand(batch, k + 1, 8, generator=g) * 2 - 1,
        neighbour_chunks=torch.rand(batch, k, cfg.horizon, 8, generator=g) * 2 - 1,
        query_actions=torch.full((batch, 1), cfg.bos_id),
        cues=torch.randn(batch, k, cue.INPUT_WIDTH, generator=g),
        grasp_colours=torch.randn(batch, k, 3, generator=g),
    )  # fmt: skip


def base_alone(base: Checkpoint, ctx: Context) -> torch.Tensor:
    """What the base VLA computes for the queries of ``ctx``."""
    alone = Context(
        query_images=ctx.query_images,
        neighbour_features=torch.zeros(len(ctx.prompts), 0, 3, BASE.feature_dim),
        prompts=ctx.prompts[:, -1:],
        states=ctx.states[:, -1:],
        neighbour_chunks=torch.zeros(len(ctx.prompts), 0, BASE.horizon, 8),
        query_actions=ctx.query_actions,
    )
    return base.model.predict_chunk(alone)


def test_a_gated_network_serves_the_relative_chunk_or_exactly_the_bases() -> None:
    ricl, base = checkpoint_of(CUE, 0), checkpoint_of(BASE, 1)
    gated = gated_checkpoint(ricl, base).model
    ctx = context(4)
    relative = ricl.model.predict_chunk(ctx)
    from_base = base_alone(base, ctx)
    assert not torch.allclose(relative, from_base)
    torch.testing.assert_close(gated.query_alone_chunk(ctx), from_base, rtol=0, atol=0)
    decisions = torch.tensor([4.0, -4.0, 0.0, -0.1])  # follow, decline, at 0.5: follow, decline
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(gated, "gate_logits", lambda c: decisions[: len(c.prompts)])
        served, follow = gated.predict_gated_chunk(ctx)
    torch.testing.assert_close(follow, decisions.sigmoid())
    for row, expected in enumerate([relative, from_base, relative, from_base]):
        torch.testing.assert_close(served[row], expected[row], rtol=0, atol=1e-6)


def test_the_gate_reads_the_prompt_and_the_neighbours_grasp_colours() -> None:
    gated = gated_checkpoint(checkpoint_of(CUE, 0), checkpoint_of(BASE, 1)).model
    ctx = context(3)
    before = gated.gate_logits(ctx)
    other_prompt = dataclasses.replace(ctx, prompts=ctx.prompts.flip(0))
    assert not torch.allclose(gated.gate_logits(other_prompt), before)
    no_colour = dataclasses.replace(ctx, grasp_colours=torch.full_like(ctx.grasp_colours, np.nan))
    changed = gated.gate_logits(no_colour)
    assert torch.isfinite(changed).all() and not torch.allclose(changed, before)
    with pytest.raises(ValueError, match="grasp colours"):
        gated.gate_logits(dataclasses.replace(ctx, grasp_colours=None))


def test_what_a_gated_network_is_built_from_is_checked() -> None:
    ricl, base = checkpoint_of(CUE, 0), checkpoint_of(BASE, 1)
    with pytest.raises(ValueError, match="base VLA"):
        gated_checkpoint(ricl, ricl)
    with pytest.raises(ValueError, match="relative-head"):
        hidden = dataclasses.replace(CUE, chunk_head="hidden", object_cue=False)
        gated_checkpoint(checkpoint_of(hidden, 0), base)
    other_norm = dataclasses.replace(base, norm=NormStats(NORM.actions, NORM.actions))
    other_norm.norm = NormStats(QuantileStats([0.0] * 8, [2.0] * 8), NORM.actions)
    with pytest.raises(ValueError, match="normalise"):
        gated_checkpoint(ricl, other_norm)
    other_front_end = checkpoint_of(BASE, 2)
    torch.nn.init.normal_(next(other_front_end.model.front_end.parameters()))
    with pytest.raises(ValueError, match="front end"):
        gated_checkpoint(ricl, other_front_end)
    with pytest.raises(ValueError, match="grasp colours"):
        RiclTransformer(dataclasses.replace(BASE, context_gate=True))
    with pytest.raises(ValueError, match="minilm"):
        RiclTransformer(dataclasses.replace(CUE, prompt_encoder="learned", context_gate=True))


def test_novel_prompts_name_nothing_of_the_suite() -> None:
    prompts = gate.novel_prompts(200)
    assert len(set(prompts)) == 200
    assert not set(prompts) & {t.prompt for t in SUITE}
    # no object or receptacle of any suite task, priming or held out, by its head noun
    suite_words = {w for t in SUITE for w in t.prompt.replace(",", "").split()}
    assert {"egg", "squeegee", "block", "bowl", "tray"} <= suite_words
    heads = {phrase.split()[-1] for phrase in (*gate.NOVEL_OBJECTS, *gate.NOVEL_PLACES)}
    assert not heads & suite_words, heads & suite_words


def test_a_gate_trains_on_priming_demos_and_serves(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=3, demos_per_task=5, steps=14)
    cache = tmp_path / "cache"
    tiny_base = dataclasses.replace(BASE, prompt_dim=384, image_size=TINY.image_size)
    quick(tmp_path / "base", demos_dir, cache, steps=2, config=tiny_base)
    tiny_ricl = dataclasses.replace(tiny_base, num_neighbours=3, interpolation=True)
    encoder = TinyEncoder()
    prime([demos_dir], tmp_path / "ricl", encoder, encoder.encoder_id, tiny_ricl,
          train_config(max_steps=2, seed=0, freeze_front_end=True),
          init_from=tmp_path / "base", cache_dir=cache, progress=False, **FAST)  # fmt: skip
    tiny_cue = dataclasses.replace(tiny_ricl, chunk_head="relative", object_cue=True)
    prime([demos_dir], tmp_path / "cue", encoder, encoder.encoder_id, tiny_cue,
          train_config(max_steps=2, seed=0, heads="chunk"), init_from=tmp_path / "ricl",
          cache_dir=cache, progress=False, **FAST)  # fmt: skip
    out = tmp_path / "gated"
    train_gate(tmp_path / "cue", tmp_path / "base", [demos_dir], out, encoder,
               GateConfig(steps=6, batch_size=8, novel_prompts=16), cache_dir=cache,
               progress=False)  # fmt: skip
    gated, ricl, base = (load_checkpoint(tmp_path / n) for n in ("gated", "cue", "base"))
    assert gated.config.context_gate
    report = gated.meta.training["gate"]
    assert set(report["validation_accuracy"]) == set(KINDS)
    assert all(0.0 <= v <= 1.0 for v in report["validation_accuracy"].values())
    assert report["queries"] > 0 and report["last_50"]["loss"] > 0
    assert_weights_come_from_their_sources(gated, ricl, base)
    assert_a_predictor_serves_the_gate(gated, demos_dir)


def assert_weights_come_from_their_sources(gated, ricl, base) -> None:
    ricl_w, base_w = ricl.model.state_dict(), base.model.state_dict()
    for name, value in gated.model.state_dict().items():
        if name.startswith("context_gate."):
            continue
        if name.startswith(KEPT_FROM_RICL):
            torch.testing.assert_close(value, ricl_w[name], rtol=0, atol=0)
        elif name == "group_emb.weight":
            torch.testing.assert_close(value[-1], base_w[name][0], rtol=0, atol=0)
        else:
            torch.testing.assert_close(value, base_w[name], rtol=0, atol=0)


def assert_a_predictor_serves_the_gate(gated, demos_dir: Path) -> None:
    predictor = Predictor(gated, head="chunk")
    demo = np.load(next(demos_dir.glob("*/demo_0001.npz")), allow_pickle=False)
    frames = [demo[f"observation/{c}_image"] for c in ("top", "side", "wrist")]
    stored = predictor.encode_steps(frames, demo["actions"])
    query = SimpleNamespace(images=[f[3] for f in frames], state=demo["observation/state"][3],
                            prompt="move the red block 0")  # fmt: skip
    neighbours = [
        SimpleNamespace(distance=1.0, actions=action_chunk(demo["actions"], j, predictor.horizon),
                        prompt="move the red block 0", state=demo["observation/state"][j],
                        policy_features=stored[j])
        for j in range(3)
    ]  # fmt: skip
    prediction = predictor.predict([query], [neighbours])[0]
    assert prediction.context_gate is not None and 0.0 <= prediction.context_gate <= 1.0
    assert np.isfinite(prediction.actions).all()


def test_recolouring_gives_a_row_one_new_colour_and_keeps_a_missing_one_missing() -> None:
    from model.train_gate import recolour

    colours = torch.stack([torch.full((3, 3), 5.0), torch.full((3, 3), 7.0)])
    colours[1, 2] = float("nan")  # a neighbour that grasps nothing
    untouched = colours.clone()
    recolour(colours, 0.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(colours, untouched, equal_nan=True)
    recolour(colours, 1.0, torch.Generator().manual_seed(0))
    assert torch.isnan(colours[1, 2]).all() and torch.isfinite(colours[1, :2]).all()
    for row in colours:
        present = row[torch.isfinite(row).all(-1)]
        assert (present == present[0]).all()  # one colour per row
    assert not torch.allclose(colours[0], untouched[0])
    assert not torch.allclose(colours[0, 0], colours[1, 0])


def test_the_diagnostics_count_the_queries_whose_demos_the_gate_declined() -> None:
    from experiments import figures

    assert figures.GATE_THRESHOLD == gate.THRESHOLD
    queries = [{"context_gate": g} for g in (0.9, 0.2, 0.6, 0.1)]
    declined = 10  # the column, after the leading empty cell of the markdown row

    def column(row: str) -> str:
        return row.split("|")[declined].strip()

    assert column(figures.diagnostics_row("ricl", "t", queries)) == "2 (50 %)"
    assert column(figures.diagnostics_row("replay", "t", [{}])) == "-"  # no gate: no count
