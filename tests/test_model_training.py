"""Training on synthetic demo folders: caching, neighbours, overfitting, determinism, resume."""

from __future__ import annotations

import fcntl
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from doubles import TinyEncoder, write_synthetic_demos
from safetensors.torch import load_file

from client import schema
from client.demos import aux_labels_path
from model.batch import STATE_HIDDEN
from model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from model.data import DemoRecord, load_demos, training_neighbours
from model.dataset import HAND_COLUMNS, Augment
from model.inference import Predictor
from model.model import RiclConfig
from model.train import (
    TrainConfig,
    calibrate,
    compute_loss,
    finetune,
    pretrain_front_end,
    prime,
    score_by_lambda,
    set_serving,
    training_set,
)
from model.train_cli import FINETUNE_DEFAULTS, PRIME_DEFAULTS, _parser, _train_config, main
from retrieval_store.demo import action_chunk, unfinished_steps

SIDE = 16  # the front end's input in these tests
TINY = RiclConfig(
    d_model=32,
    n_layers=2,
    n_heads=2,
    prompt_encoder="learned",
    image_size=SIDE,
    conv_width=16,
    keypoints=4,
)
FAST = {"fast_vocab": 256, "fast_scale": 2.0}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory) -> Path:
    return write_synthetic_demos(
        tmp_path_factory.mktemp("demos"), tasks=2, demos_per_task=3, steps=14
    )


class CountingEncoder(TinyEncoder):
    def __init__(self) -> None:
        super().__init__()
        self.images_encoded = 0

    def encode(self, images: np.ndarray) -> np.ndarray:
        self.images_encoded += len(images)
        return super().encode(images)


def train_config(**overrides) -> TrainConfig:
    settings = dict(
        epochs=3, batch_size=8, lr=3e-3, warmup_steps=2, checkpoint_every=2, bf16=False,
        pool_size=None,
    )  # fmt: skip
    return TrainConfig(**{**settings, **overrides})


def quick(
    out: Path,
    demos_dir: Path,
    cache: Path,
    steps: int,
    resume: bool = False,
    config: RiclConfig = TINY,
    seed: int = 0,
    init_from: Path | None = None,
    heads: str = "both",
):
    encoder = TinyEncoder()
    return prime(
        [demos_dir],
        out,
        encoder,
        encoder.encoder_id,
        config,
        train_config(max_steps=steps, seed=seed, heads=heads),
        init_from=init_from,
        cache_dir=cache,
        resume=resume,
        progress=False,
        **FAST,
    )


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "model.safetensors"))


def test_images_and_retrieval_embeddings_are_computed_once(demos_dir: Path, tmp_path) -> None:
    encoder = CountingEncoder()
    first = load_demos(demos_dir, encoder, SIDE, tmp_path / "cache")
    steps = sum(d.length for d in first)
    assert encoder.images_encoded == steps  # the top camera only
    second = load_demos(demos_dir, encoder, SIDE, tmp_path / "cache")
    assert encoder.images_encoded == steps  # nothing re-encoded
    np.testing.assert_array_equal(first[0].retrieval, second[0].retrieval)
    assert first[0].retrieval.shape == (first[0].length, 4 * 8)
    assert first[0].images.shape == (first[0].length, 3, SIDE, SIDE, 3)
    assert first[0].images.dtype == np.uint8
    no_retrieval = load_demos(demos_dir, None, SIDE, tmp_path / "cache")  # the base VLA's
    assert no_retrieval[0].retrieval is None
    np.testing.assert_array_equal(no_retrieval[0].images, first[0].images)


def test_neighbours_come_from_other_demos_of_the_same_task(demos_dir: Path, tmp_path) -> None:
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    found = training_neighbours(demos, 4)
    own = np.repeat(np.arange(len(demos)), [d.length for d in demos])
    assert (found.demo != own[:, None]).all()
    task = np.array([demos[i].task_id for i in own])
    neighbour_task = np.array([[demos[j].task_id for j in row] for row in found.demo])
    assert (neighbour_task == task[:, None]).all()
    assert (np.diff(found.distance, axis=1) >= 0).all()  # nearest first


@pytest.mark.parametrize("index_finished", [True, False])
def test_training_neighbours_are_the_exact_nearest_steps_of_other_demos(
    index_finished: bool,
) -> None:
    rng = np.random.default_rng(0)

    def demo(task: str, steps: int) -> DemoRecord:
        walk = np.cumsum(rng.normal(size=(steps, 64)), axis=0).astype(np.float16)
        zeros = np.zeros((steps, 8), np.float32)
        actions = zeros.copy()
        actions[steps // 3 : 2 * steps // 3, 7] = 1.0  # grasped, then released at 2T/3
        return DemoRecord(
            task, task, Path(task), np.zeros((steps, 3, 1, 1, 3)), walk, zeros, actions
        )

    demos = [demo("a", n) for n in (30, 17, 25, 40)] + [demo("b", 1), demo("b", 2)]
    found = training_neighbours(demos, 4, index_finished=index_finished)
    rows = np.concatenate([d.retrieval.astype(np.float32) for d in demos])  # type: ignore[union-attr]
    own = np.repeat(np.arange(len(demos)), [d.length for d in demos])
    step = np.concatenate([np.arange(d.length) for d in demos])
    indexed = [d.length if index_finished else unfinished_steps(d.actions) for d in demos]
    pickable = step < np.asarray(indexed)[own]
    assert index_finished or not pickable.all()  # the demos of task a have finished steps
    for query in range(len(rows)):
        same_task = np.array([demos[j].task_id == demos[own[query]].task_id for j in own])
        eligible = np.flatnonzero(same_task & (own != own[query]) & pickable)
        exact = np.linalg.norm(rows[eligible] - rows[query], axis=1)
        best = eligible[np.argsort(exact, kind="stable")][:4]
        best = np.concatenate([best, np.repeat(best[-1:], 4 - len(best))])  # tiny: repeat
        np.testing.assert_array_equal(found.demo[query], own[best])
        np.testing.assert_array_equal(found.step[query], step[best])
        np.testing.assert_allclose(
            found.distance[query], np.linalg.norm(rows[best] - rows[query], axis=1), rtol=1e-5
        )


def test_retrieval_pools_split_a_task_with_many_demos(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=6, steps=8)
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    found = training_neighbours(demos, 2, pool_size=3)
    own = np.repeat(np.arange(len(demos)), [d.length for d in demos])
    pool_of = {}
    for query, row in zip(own, found.demo, strict=True):
        pool_of.setdefault(int(query), set()).update(int(j) for j in row)
    for query, seen in pool_of.items():
        assert query not in seen and len(seen | {query}) <= 3  # never outside its pool of 3
    whole = training_neighbours(demos, 2)
    assert whole.distance[:, 0].mean() <= found.distance[:, 0].mean()  # more demos: nearer


def test_tiny_model_overfits(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    config = RiclConfig(**{**TINY.__dict__, "interpolation": False})
    encoder = TinyEncoder()
    ckpt = prime(
        [demos_dir],
        tmp_path / "ckpt",
        encoder,
        encoder.encoder_id,
        config,
        train_config(epochs=150, lr=1e-2, warmup_steps=5, checkpoint_every=10_000, shift=False),
        cache_dir=tmp_path / "cache",
        progress=False,
        **FAST,
    )
    last = ckpt.meta.training["last_50"]
    assert last["token_nll"] < 0.1 and last["chunk_l1"] < 0.1
    # teacher-forced token accuracy on the training queries
    demos = load_demos(demos_dir, encoder, SIDE, tmp_path / "cache")
    data = training_set(demos, ckpt, train_config())
    data.refresh_features(ckpt.model, progress=False)
    batch = data.batch(np.arange(len(data)), torch.Generator(), Augment(shift=False))
    with torch.no_grad():
        logits, chunk = ckpt.model(batch.context)
    real = ~batch.ignore
    accuracy = (logits.argmax(-1)[real] == batch.targets[real]).float().mean()
    assert accuracy > 0.97
    assert float((chunk - batch.target_chunks).abs().mean()) < 0.1


def test_training_is_deterministic_and_resumable(demos_dir: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    quick(tmp_path / "a", demos_dir, cache, steps=4)
    quick(tmp_path / "b", demos_dir, cache, steps=4)
    quick(tmp_path / "c", demos_dir, cache, steps=2)  # "interrupted" after its checkpoint
    quick(tmp_path / "c", demos_dir, cache, steps=4, resume=True)
    a, b, c = (weights(tmp_path / name) for name in "abc")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0)
        torch.testing.assert_close(a[name], c[name], rtol=0, atol=0)
    quick(tmp_path / "d", demos_dir, cache, steps=4, seed=1)
    other_seed = weights(tmp_path / "d")
    assert any(not torch.equal(a[n], other_seed[n]) for n in a)


def _queries(demos, predictor: Predictor):
    """Queries from demo 0 with neighbours from demo 1 (duck-typed like the server's)."""
    query_demo, other = demos[0], demos[1]
    frames = [np.asarray(other.images[:, c]) for c in range(3)]
    other_features = predictor.encode_steps(frames, other.actions)
    queries, neighbours = [], []
    for step in (0, 5):
        queries.append(
            SimpleNamespace(
                images=[np.asarray(query_demo.images[step, c]) for c in range(3)],
                state=query_demo.state[step],
                prompt=query_demo.prompt,
            )
        )
        neighbours.append(
            [
                SimpleNamespace(
                    distance=0.5 * j,
                    actions=action_chunk(other.actions, step + j, 15),
                    state=other.state[step + j],
                    policy_features=other_features[step + j],
                    prompt=other.prompt,
                )
                for j in range(predictor.config.num_neighbours)
            ]
        )
    return queries, neighbours


def test_save_load_gives_identical_outputs(demos_dir: Path, tmp_path: Path) -> None:
    ckpt = quick(tmp_path / "ckpt", demos_dir, tmp_path / "cache", steps=3)
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.meta.d_max == ckpt.meta.d_max and loaded.config == ckpt.config
    assert loaded.meta.encoder_id == TinyEncoder().encoder_id
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    for head in ("tokens", "chunk"):
        fresh_predictor = Predictor(ckpt, head=head)
        queries, neighbours = _queries(demos, fresh_predictor)
        fresh = fresh_predictor.predict(queries, neighbours)
        again = Predictor(loaded, head=head).predict(queries, neighbours)
        for x, y in zip(fresh, again, strict=True):
            assert x.tokens == y.tokens and x.head == head
            np.testing.assert_array_equal(x.actions, y.actions)
            assert x.interpolation_weight == y.interpolation_weight
            assert x.actions.shape == (15, 8)
            assert x.differs_from_neighbour is not None


def test_finetune_and_a_base_that_primes_ricl(demos_dir: Path, tmp_path: Path) -> None:
    base_config = RiclConfig(**{**TINY.__dict__, "num_neighbours": 0, "interpolation": False})
    base = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=2, config=base_config)
    assert base.meta.d_max is None  # the base retrieves nothing
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    base_predictor = Predictor(base, head="chunk")
    queries, _ = _queries(demos, base_predictor)
    results = base_predictor.predict(queries, [[] for _ in queries])
    assert all(r.actions.shape == (15, 8) and r.interpolation_weight == 0.0 for r in results)
    assert all(r.differs_from_neighbour is None for r in results)

    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=2,
                   init_from=tmp_path / "base")  # fmt: skip
    assert primed.tokenizer.vocab_size == base.tokenizer.vocab_size
    assert primed.meta.training["stages"][0]["init_from"] == "base"  # a name, not a path
    tuned = finetune(
        demos_dir / "task-0",
        tmp_path / "primed",
        tmp_path / "tuned",
        TinyEncoder(),
        train_config(epochs=1, warmup_steps=1, checkpoint_every=100),
        cache_dir=tmp_path / "cache",
        progress=False,
    )
    assert tuned.meta.d_max == primed.meta.d_max  # d_max comes from priming
    assert [s["stage"] for s in tuned.meta.training["stages"]] == ["prime", "finetune"]
    assert tuned.meta.training["stages"][1]["tasks"] == 1


def test_cli_prime_with_the_real_encoder(demos_dir: Path, tmp_path: Path, capsys) -> None:
    main(
        [
            "prime",
            "--demos",
            str(demos_dir),
            "--out",
            str(tmp_path / "cli"),
            "--encoder",
            "efficientnet-lite0@32",
            "--image-size",
            str(SIDE),
            "--d-model",
            "32",
            "--n-layers",
            "1",
            "--n-heads",
            "2",
            "--max-steps",
            "2",
            "--batch-size",
            "4",
            "--fast-vocab",
            "256",
            "--fast-scale",
            "2",
            "--cache-dir",
            str(tmp_path / "cache"),
            "--prompt-encoder",
            "learned",
            "--interpolation-lambda",
            "1.5",
            "--fp32",
        ]
    )
    ckpt = load_checkpoint(tmp_path / "cli")
    assert ckpt.config.interpolation_lambda == 1.5  # trained with it, so served with it
    assert Predictor(ckpt).interpolation_lambda == 1.5
    assert ckpt.meta.encoder_id == "efficientnet-lite0@32/pool2x2"
    assert ckpt.meta.encoder_spec == "efficientnet-lite0@32"
    assert ckpt.config.image_size == SIDE
    assert '"step": 2' in capsys.readouterr().out


def test_calibrate_picks_the_lowest_nll_lambda(demos_dir: Path, tmp_path: Path) -> None:
    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=4)
    assert primed.meta.serve_lambda is None and Predictor(primed).interpolation_lambda == 10.0
    calibrated = calibrate(
        tmp_path / "primed", demos_dir, TinyEncoder(), queries=40, cache_dir=tmp_path / "cache"
    )
    record = calibrated.meta.training["calibrations"][-1]
    assert record["head"] == "tokens"
    scores = record["nll_per_token_by_lambda"]
    assert len(set(scores.values())) == len(scores)  # lambda changes the objective
    best = min(scores, key=scores.__getitem__)
    assert calibrated.meta.serve_lambda == float(best)
    assert primed.meta.choice("serve_lambda").startswith("not chosen")
    assert "lowest teacher-forced nll_per_token" in calibrated.meta.choice("serve_lambda")
    reloaded = load_checkpoint(tmp_path / "primed")
    assert Predictor(reloaded).interpolation_lambda == float(best)
    assert torch.equal(weights(tmp_path / "primed")["head.weight"], primed.model.head.weight)
    again = calibrate(
        tmp_path / "primed", demos_dir, TinyEncoder(), lambdas=(3.0,), cache_dir=tmp_path / "cache"
    )
    assert again.meta.serve_lambda == 3.0 and len(again.meta.training["calibrations"]) == 2
    assert "by hand" in again.meta.choice("serve_lambda")
    reloaded = load_checkpoint(tmp_path / "primed")
    # the score is the interpolated NLL: copies that are always right favour a small lambda
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    data = training_set(demos, reloaded, train_config())
    original = data.batch

    def perfect_copies(*args, **kwargs):
        batch = original(*args, **kwargs)
        batch.copy_tokens = batch.targets.masked_fill(batch.ignore, reloaded.config.eos_id)
        return batch

    data.batch = perfect_copies  # type: ignore[method-assign]
    perfect = score_by_lambda(reloaded, data, np.arange(10), (10.0, 0.5))
    assert perfect[0.5] < perfect[10.0]


def test_calibrate_scores_the_chunk_head_by_the_interpolated_chunks_l1(
    demos_dir: Path, tmp_path: Path
) -> None:
    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=4, heads="chunk")
    assert primed.meta.default_head == "chunk"
    calibrated = calibrate(
        tmp_path / "primed", demos_dir, TinyEncoder(), queries=40, cache_dir=tmp_path / "cache"
    )
    record = calibrated.meta.training["calibrations"][-1]
    assert record["head"] == "chunk" and "nll_per_token_by_lambda" not in record
    scores = record["chunk_l1_by_lambda"]
    assert calibrated.meta.serve_lambda == float(min(scores, key=scores.__getitem__))
    assert "chunk_l1 of the chunk head" in calibrated.meta.choice("serve_lambda")
    # a neighbour whose chunk is the true one makes the neighbour-heavy (small) lambda win
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    data = training_set(demos, calibrated, train_config(heads="chunk"))
    original = data.batch

    def perfect_neighbours(*args, **kwargs):
        batch = original(*args, **kwargs)
        batch.context.neighbour_chunks[:, 0] = batch.target_chunks
        return batch

    data.batch = perfect_neighbours  # type: ignore[method-assign]
    perfect = score_by_lambda(calibrated, data, np.arange(10), (10.0, 0.5), "chunk")
    assert perfect[0.5] < perfect[10.0]


def test_serving_defaults_record_how_they_were_chosen(
    demos_dir: Path, tmp_path: Path, capsys
) -> None:
    quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    with pytest.raises(SystemExit):  # no --reason
        main(["serve", str(tmp_path / "base"), "--head", "chunk"])
    with pytest.raises(ValueError, match="how the serving values were chosen"):
        set_serving(tmp_path / "base", " ", head="chunk")
    main(["serve", str(tmp_path / "base"), "--head", "chunk", "--hide-joints", "yes",
          "--reason", "closed-loop gate"])  # fmt: skip
    ckpt = load_checkpoint(tmp_path / "base")
    assert ckpt.meta.serve_head == "chunk" and ckpt.meta.serve_hide_joints
    assert ckpt.meta.choice("serve_head") == ckpt.meta.choice("serve_hide_joints")
    assert ckpt.meta.choice("serve_head") == "closed-loop gate"
    assert ckpt.meta.choice("serve_lambda").startswith("not chosen")
    assert Predictor(ckpt).hide_joints and not Predictor(ckpt, hide_joints=False).hide_joints
    assert "closed-loop gate" in capsys.readouterr().out
    assert ckpt.meta.index_finished  # as its training retrieval did
    main(["serve", str(tmp_path / "base"), "--index-finished", "no", "--reason", "diagnosis"])
    ckpt = load_checkpoint(tmp_path / "base")
    assert ckpt.meta.serve_index_finished is False and not ckpt.meta.index_finished
    assert ckpt.meta.choice("serve_index_finished") == "diagnosis"
    assert ckpt.meta.serve_hide_joints  # the values set before are kept
    ckpt.meta.training["train_config"]["heads"] = "chunk"
    save_checkpoint(tmp_path / "base", ckpt)
    with pytest.raises(ValueError, match="trained its chunk head only"):
        set_serving(tmp_path / "base", "by hand", head="tokens")


def test_augmented_contexts(demos_dir: Path, tmp_path: Path) -> None:
    """A wrong prompt is another task's; unrelated neighbours come from other tasks."""
    ckpt = quick(tmp_path / "ckpt", demos_dir, tmp_path / "cache", steps=1)
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    data = training_set(demos, ckpt, train_config())
    data.refresh_features(ckpt.model, progress=False)
    rows = np.arange(len(data))
    plain = data.batch(rows, torch.Generator().manual_seed(0), Augment(shift=False))
    own_task = data.task_of_row[rows]
    np.testing.assert_array_equal(
        plain.context.prompts[:, -1].numpy(), data.prompt_of_task[own_task]
    )
    wrong = data.batch(rows, torch.Generator().manual_seed(0), Augment(False, wrong_prompt=1.0))
    other = 1 - own_task  # two tasks
    np.testing.assert_array_equal(wrong.context.prompts[:, 0].numpy(), data.prompt_of_task[other])
    np.testing.assert_array_equal(wrong.context.prompts[:, -1].numpy(), data.prompt_of_task[other])
    unrelated = data.batch(
        rows, torch.Generator().manual_seed(0), Augment(False, unrelated_neighbours=1.0)
    )
    chunks = unrelated.context.neighbour_chunks.numpy()
    for i, row in enumerate(rows):
        same = np.flatnonzero(data.task_of_row == data.task_of_row[row])
        assert not any(np.array_equal(chunks[i, 0], data.chunks[r]) for r in same)
    assert (unrelated.distance >= plain.distance).float().mean() > 0.9  # farther, as they are
    np.testing.assert_array_equal(unrelated.context.prompts.numpy(), plain.context.prompts.numpy())
    hidden = data.batch(rows, torch.Generator().manual_seed(0), Augment(False, state_dropout=1.0))
    states, plain_states = hidden.context.states.numpy(), plain.context.states.numpy()
    assert (states[:, -1, :7] == STATE_HIDDEN).all()  # the query's joints
    np.testing.assert_array_equal(states[:, -1, 7], plain_states[:, -1, 7])  # its gripper
    np.testing.assert_array_equal(states[:, :-1], plain_states[:, :-1])  # the neighbours'


def test_the_aux_loss_reads_privileged_labels_where_demos_have_them(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    first = sorted((demos_dir / "task-0").glob("demo_*.npz"))[0]
    steps = len(np.load(first)["actions"])
    np.save(aux_labels_path(first), np.full((steps, 5), 0.3, np.float32))
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    assert demos[0].aux is not None and demos[1].aux is None
    base_config = RiclConfig(**{**TINY.__dict__, "num_neighbours": 0, "interpolation": False})
    base = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=2, config=base_config)
    data = training_set(demos, base, train_config())
    batch = data.batch(np.arange(len(data)), torch.Generator(), Augment(shift=False))
    assert int(batch.has_aux.sum()) == steps
    with torch.no_grad():
        _, parts = compute_loss(base.model, batch, 1.0, train_config())
        _, chunk_only = compute_loss(base.model, batch, 1.0, train_config(aux_loss_weight=0.0))
        _, _, aux, _ = base.model.forward_with_aux(batch.context)
    expected = ((aux[:steps] - 0.3) ** 2).mean().sqrt() * 100  # cm, labelled rows only
    assert parts["aux_cm"] == pytest.approx(float(expected), rel=1e-3)
    assert parts["slots_cm"] == 0.0  # a label file of 5 columns: no scene-item slots
    assert "aux_cm" not in chunk_only


def test_the_front_end_learns_alone_to_locate_items(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    base = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    with pytest.raises(ValueError, match="no privileged labels"):
        pretrain_front_end([demos_dir], tmp_path / "base", tmp_path / "fe", 2, train_config())
    width = base.config.aux_dim + 3 * base.config.aux_slots
    for demo in sorted((demos_dir / "task-0").glob("demo_*.npz")):
        labels = np.full((len(np.load(demo)["actions"]), width), 0.25, np.float32)
        labels[:, -3:] = np.nan  # an item not in the scene: no loss
        np.save(aux_labels_path(demo), labels)
    cfg = train_config(lr=3e-2, warmup_steps=1, batch_size=8)
    trained = pretrain_front_end(
        [demos_dir], tmp_path / "base", tmp_path / "fe", 60, cfg, tmp_path / "cache", False
    )
    (stage,) = [s for s in trained.meta.training["stages"] if s["stage"] == "front-end"]
    before, after = weights(tmp_path / "base"), weights(tmp_path / "fe")
    assert stage["slots_cm_last_50"] < 5.0  # from tens of cm: it learned the positions
    assert not torch.equal(before["front_end.encoders.0.keypoint_maps.weight"],
                           after["front_end.encoders.0.keypoint_maps.weight"])  # fmt: skip
    others = [k for k in before if not k.startswith(("front_end.", "slot_heads."))]
    assert others and all(torch.equal(before[k], after[k]) for k in others)


def _label_scene_items(demos_dir: Path, width: int) -> None:
    for demo in sorted(demos_dir.glob("*/demo_*.npz")):
        labels = np.full((len(np.load(demo)["actions"]), width), 0.25, np.float32)
        np.save(aux_labels_path(demo), labels)


def test_a_wrist_camera_is_asked_where_items_are_relative_to_the_hand() -> None:
    from model.train import WRIST_CAMERA, hand_relative, slot_loss

    slots_per_camera, task_dims = 2, 5
    item, tcp, yaw = np.array([0.6, 0.2, 0.1]), np.array([0.5, 0.1, 0.3]), np.pi / 2
    row = np.full(task_dims + 3 * slots_per_camera + 4, np.nan, np.float32)
    row[task_dims : task_dims + 3] = item  # slot 1: not in the scene (NaN)
    row[-4:] = [*tcp, yaw]
    aux = torch.from_numpy(row[None])
    relative = hand_relative(aux[:, task_dims:][:, :3].view(1, 1, 3), aux, row.size - 4)
    # 0.1 m along world x and y from the hand, turned by -90 degrees: (0.1, -0.1), 0.2 below
    np.testing.assert_allclose(relative[0, 0].numpy(), [0.1, -0.1, -0.2], atol=1e-6)
    world = torch.from_numpy(item).float()
    slots = torch.zeros(1, 3, slots_per_camera, 3)
    slots[:, :, 0] = world  # every camera says where the item is in the world
    assert float(slot_loss(slots, aux, task_dims)) == pytest.approx(0.0, abs=1e-10)
    in_hand_frame = float(slot_loss(slots, aux, task_dims, (WRIST_CAMERA,)))
    assert in_hand_frame > 0.1  # the wrist camera should have said (0.1, -0.1, -0.2)
    slots[:, WRIST_CAMERA, 0] = relative[0, 0]
    assert float(slot_loss(slots, aux, task_dims, (WRIST_CAMERA,))) == pytest.approx(0, abs=1e-8)
    old_labels = aux[:, :-4]  # label files written before the hand columns: no such target
    slots[:, WRIST_CAMERA, 0] = 99.0
    assert float(slot_loss(slots, old_labels, task_dims, (WRIST_CAMERA,))) == 0.0
    assert float(slot_loss(slots, old_labels, task_dims)) > 1.0  # world targets as before


def test_cached_query_features_give_the_losses_the_images_give(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    base = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    data = training_set(demos, base, train_config())
    rows = np.arange(len(data))
    data.refresh_features(base.model, progress=False)
    from_images = data.batch(rows, torch.Generator(), Augment(shift=False))
    data.cache_query_features(base.model, views=3, seed=0, progress=False)
    from_cache = data.batch(rows, torch.Generator(), Augment(shift=False))
    assert from_cache.context.query_features is not None
    assert from_cache.context.query_images.numel() == 0  # no pixels are loaded
    with torch.no_grad():
        expected = base.model.encode_images(from_images.context.query_images)
        own, _ = compute_loss(base.model, from_images, 1.0, train_config())
        cached, _ = compute_loss(base.model, from_cache, 1.0, train_config())
    torch.testing.assert_close(from_cache.context.query_features, expected, atol=2e-3, rtol=2e-3)
    assert float(cached) == pytest.approx(float(own), rel=1e-3)
    views = data.query_features.astype(np.float32)  # type: ignore[union-attr]
    assert not np.allclose(views[:, 0], views[:, 1])  # the shifted views differ
    shifted = data.batch(rows, torch.Generator().manual_seed(1), Augment(shift=True))
    assert not torch.allclose(shifted.context.query_features, from_cache.context.query_features)


def _base_and_its_demos(tmp_path: Path) -> tuple[Checkpoint, list[DemoRecord]]:
    """A one-step base on two synthetic 8-step demos, and those demos loaded."""
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    base = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    return base, load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")


def test_query_features_are_kept_on_disk_for_the_same_front_end_and_demos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from model.dataset import TrainingSet

    base, demos = _base_and_its_demos(tmp_path)
    features = tmp_path / "features"
    first = training_set(demos, base, train_config())
    first.cache_query_features(base.model, views=2, seed=0, progress=False, cache_dir=features)
    assert len(list((features / "query-features").glob("*.npy"))) == 1
    encoded = TrainingSet._encode_steps
    calls: list[int] = []

    def counted(self: TrainingSet, *args: object, **kwargs: object) -> np.ndarray:
        calls.append(1)
        return encoded(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(TrainingSet, "_encode_steps", counted)
    again = training_set(demos, base, train_config())
    again.cache_query_features(base.model, views=2, seed=0, progress=False, cache_dir=features)
    assert calls == []  # read back, not encoded
    np.testing.assert_array_equal(again.query_features, first.query_features)
    for change in ("views", "weights", "demos"):  # each must miss the cache
        views, subset = (3 if change == "views" else 2), demos[::-1] if change == "demos" else demos
        if change == "weights":
            with torch.no_grad():
                next(base.model.front_end.parameters()).add_(0.1)
        other = training_set(subset, base, train_config())
        other.cache_query_features(base.model, views, seed=0, progress=False, cache_dir=features)
        assert other.query_features.shape[:2] == (len(other), views)  # type: ignore[union-attr]
    assert len(calls) == 3
    assert len(list((features / "query-features").glob("*.npy"))) == 4


def test_an_interrupted_query_feature_pass_goes_on_where_it_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import model.dataset as dataset

    base, demos = _base_and_its_demos(tmp_path)
    monkeypatch.setattr(dataset, "FEATURE_BATCH", 4)
    monkeypatch.setattr(dataset, "FEATURE_SAVE_S", -1.0)  # progress saved before every batch
    whole = training_set(demos, base, train_config())
    whole.cache_query_features(base.model, 2, seed=0, progress=False, cache_dir=tmp_path / "a")
    encode = base.model.encode_images
    calls: list[int] = []

    def failing_on_the_fifth(images: torch.Tensor) -> torch.Tensor:
        calls.append(len(images))
        if len(calls) == 5:  # the third batch's first view
            raise KeyboardInterrupt
        return encode(images)

    monkeypatch.setattr(base.model, "encode_images", failing_on_the_fifth)
    cut = training_set(demos, base, train_config())
    with pytest.raises(KeyboardInterrupt):
        cut.cache_query_features(base.model, 2, seed=0, progress=False, cache_dir=tmp_path / "b")
    assert not list((tmp_path / "b" / "query-features").glob("*[0-9a-f].npy"))  # unfinished
    calls.clear()
    monkeypatch.setattr(
        base.model, "encode_images", lambda images: (calls.append(1), encode(images))[1]
    )
    resumed = training_set(demos, base, train_config())
    resumed.cache_query_features(base.model, 2, seed=0, progress=False, cache_dir=tmp_path / "b")
    batches = -(-len(resumed) // 4)
    assert len(calls) == 2 * (batches - 2)  # two views of each batch but the first two
    np.testing.assert_array_equal(resumed.query_features, whole.query_features)
    entry = tmp_path / "b" / "query-features"
    left = sorted(p.suffix for p in entry.iterdir())
    assert left == [".lock", ".npy"]  # the partial files are gone
    (cached,) = entry.glob("*.npy")
    cached.unlink()  # a second run while another fills the same entry: its own array
    with open(cached.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        other = training_set(demos, base, train_config())
        other.cache_query_features(base.model, 2, seed=0, progress=False, cache_dir=entry.parent)
    np.testing.assert_array_equal(other.query_features, whole.query_features)
    assert sorted(p.suffix for p in entry.iterdir()) == [".lock"]  # the other run's to write


def test_prime_can_train_the_front_end_first_and_then_freeze_it(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    _label_scene_items(demos_dir, TINY.aux_dim + 3 * TINY.aux_slots)
    base_config = RiclConfig(**{**TINY.__dict__, "num_neighbours": 0, "interpolation": False})
    encoder = TinyEncoder()

    def run(out: Path, steps: int, resume: bool = False, init_from: Path | None = None):
        cfg = train_config(
            max_steps=steps, front_end_steps=4, freeze_front_end=True, feature_views=2
        )
        cache = tmp_path / "cache"
        return prime([demos_dir], out, encoder, encoder.encoder_id, base_config, cfg,
                     cache_dir=cache, resume=resume, progress=False, init_from=init_from,
                     **FAST)  # fmt: skip

    run(tmp_path / "front-end-only", steps=0)  # saved by the front-end stage alone
    trained = run(tmp_path / "policy", steps=3)
    stages = [s["stage"] for s in trained.meta.training["stages"]]
    assert stages == ["front-end", "prime"]
    located, policy = weights(tmp_path / "front-end-only"), weights(tmp_path / "policy")
    front = [k for k in located if k.startswith("front_end.")]
    assert front and all(torch.equal(located[k], policy[k]) for k in front)  # frozen
    assert not torch.equal(located["chunk_head.0.weight"], policy["chunk_head.0.weight"])
    resumed = run(tmp_path / "policy", steps=5, resume=True)
    assert [s["stage"] for s in resumed.meta.training["stages"]] == stages  # not redone
    assert resumed.meta.training["step"] == 5
    continued = run(tmp_path / "continued", steps=0, init_from=tmp_path / "policy")
    first = continued.meta.training["stages"][0]
    assert (first["stage"], first["init_from"]) == ("front-end", "policy")


def test_a_frozen_front_end_gives_the_neighbours_the_cached_features(
    demos_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from model.dataset import TrainingSet

    def never(*_: object, **__: object) -> None:
        raise AssertionError("a fixed front end needs no feature refresh")

    monkeypatch.setattr(TrainingSet, "refresh_features", never)
    seen: list[TrainingSet] = []
    cache = TrainingSet.cache_query_features

    def caching(self: TrainingSet, *args: object, **kwargs: object) -> None:
        cache(self, *args, **kwargs)  # type: ignore[arg-type]
        seen.append(self)

    monkeypatch.setattr(TrainingSet, "cache_query_features", caching)
    encoder = TinyEncoder()
    cfg = train_config(max_steps=3, freeze_front_end=True, feature_views=2)
    prime([demos_dir], tmp_path / "ricl", encoder, encoder.encoder_id, TINY, cfg,
          cache_dir=tmp_path / "cache", progress=False, **FAST)  # fmt: skip
    (data,) = seen
    assert data.features is not None and data.query_features is not None
    np.testing.assert_array_equal(data.features, data.query_features[:, 0])


def test_the_command_line_defaults_are_the_config_dataclass() -> None:
    parser = _parser()
    runs = {
        "prime": (["prime", "--demos", "d", "--out", "o"], PRIME_DEFAULTS),
        "finetune": (["finetune", "--task-demos", "d", "--from", "c", "--out", "o"],
                     FINETUNE_DEFAULTS),
    }  # fmt: skip
    for argv, defaults in runs.values():
        assert _train_config(parser.parse_args(argv)) == defaults
    assert PRIME_DEFAULTS.epochs != FINETUNE_DEFAULTS.epochs  # and epochs is read


def test_bf16_autocast_is_the_default_only_where_the_cpu_has_it(monkeypatch) -> None:
    """Without AVX512-BF16 or AMX, torch's bf16 GEMM fallback made a step ~16x slower."""
    import torch

    from model.train import TrainConfig

    for avx512_bf16, amx, expected in (
        (False, False, False),
        (True, False, True),
        (False, True, True),
    ):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v)
        assert TrainConfig().bf16 is expected


def test_perception_scores_each_cameras_read_out_of_the_primary_object(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """experiments.perception: the slot heads made to answer one fixed point, so each
    camera's error is the distance from it to the object's labelled slot (found by
    matching the task's own target), in the world and, for the wrist, relative to the hand."""
    from experiments import perception

    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    ckpt = quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    cfg = ckpt.config
    answer = np.zeros((cfg.aux_slots, 3), np.float32)
    answer[2] = (0.30, 0.20, 0.10)  # the object's slot answers this point, every camera
    with torch.no_grad():
        for head in ckpt.model.slot_heads:
            head.weight.zero_()
            head.bias.copy_(torch.from_numpy(answer.reshape(-1)))
    save_checkpoint(tmp_path / "fixed", ckpt)
    width = cfg.aux_dim + 3 * cfg.aux_slots + HAND_COLUMNS
    for demo in sorted((demos_dir / "task-0").glob("demo_*.npz")):
        labels = np.full((len(np.load(demo)["actions"]), width), np.nan, np.float32)
        labels[:, :3] = (0.25, 0.25, 0.25)  # the task's object ...
        labels[:, cfg.aux_dim + 6 : cfg.aux_dim + 9] = (0.25, 0.25, 0.25)  # ... is slot 2
        labels[:, cfg.aux_dim : cfg.aux_dim + 3] = (0.30, 0.20, 0.10)  # another item
        labels[:, -4:] = (0.25, 0.20, 0.25, 0.0)  # the hand 5 cm from it, yaw 0
        np.save(aux_labels_path(demo), labels)
    out = tmp_path / "perception.json"
    args = [str(tmp_path / "fixed"), str(demos_dir / "task-0"), "--out", str(out)]
    assert perception.main(args) == 0
    world = json.loads(out.read_text())["all_steps"]
    expected = 100 * float(np.linalg.norm([0.05, -0.05, -0.15]))
    assert all(world[c]["rms_cm"] == pytest.approx(expected, rel=1e-4) for c in world)
    assert perception.main([*args, "--wrist-relative"]) == 0
    relative = json.loads(out.read_text())["all_steps"]
    # relative to the hand the object is at (0, 0.05, 0); the head still answers (0.3, 0.2, 0.1)
    assert relative["wrist"]["rms_cm"] == pytest.approx(
        100 * float(np.linalg.norm([0.30, 0.15, 0.10])), rel=1e-4
    )
    assert relative["top"]["rms_cm"] == pytest.approx(expected, rel=1e-4)
    assert "wrist relative to the hand" in capsys.readouterr().out


def test_the_neighbour_probe_scores_informative_features_below_uninformative_ones() -> None:
    """experiments.neighbours: a feature that says which chunk a step has finds a neighbour
    with that chunk (error 0); one that says nothing finds an arbitrary one."""
    from experiments.neighbours import copied_error, nearest_rows, same_step_error

    rng = np.random.default_rng(0)
    kinds = [rng.integers(0, 4, 12) for _ in range(3)]  # each step is one of 4 situations
    chunk_of = rng.normal(size=(4, 5, 8)).astype(np.float32)
    chunks = [chunk_of[k] for k in kinds]
    telling = [np.eye(4, dtype=np.float32)[k] * 10 for k in kinds]
    blind = [rng.normal(size=(12, 4)).astype(np.float32) for _ in kinds]
    assert np.all(copied_error(chunks, nearest_rows(telling), "mean") == 0)
    assert copied_error(chunks, nearest_rows(blind), "mean").mean() > 0.5
    # the object's distance: demo 0's steps sit at (0, 0), the others' at (3, 4)
    positions = [np.zeros((12, 2), np.float32), *(np.full((12, 2), (3.0, 4.0), np.float32),) * 2]
    missed = copied_error(positions, nearest_rows(telling), "distance")
    assert missed.shape == (36,) and set(np.round(missed, 5)) <= {0.0, 5.0}
    np.testing.assert_allclose(missed[:12], 5.0)  # demo 0's neighbours are all elsewhere
    same = [np.ones((3, 5, 8), np.float32), 3 * np.ones((4, 5, 8), np.float32)]
    # demo 0 against demo 1's mean (3): 2 at every step; demo 1 against demo 0 held at its end
    np.testing.assert_allclose(same_step_error(same), [2.0] * 7)


def test_the_neighbour_probe_runs_on_a_checkpoint_and_demos(
    demos_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from experiments import neighbours

    quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=1)
    out = tmp_path / "neighbours.json"
    argv = [str(tmp_path / "base"), str(demos_dir), "--encoder", "efficientnet-lite0@32",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]  # fmt: skip
    assert neighbours.main(argv) == 0
    results = json.loads(out.read_text())
    assert sorted(results) == ["task-0", "task-1"]
    for task, figures in results.items():
        assert set(figures) == {"retrieval encoder", "retrieval encoder, wrist",
                                "retrieval encoder, top + wrist", "front end, top",
                                "front end, wrist", "front end, all", "wrist + scene",
                                neighbours.SAME_STEP}  # fmt: skip
        steps = sum(len(np.load(p)["actions"]) for p in (demos_dir / task).glob("demo_*.npz"))
        assert all(f["steps"] == steps and f["median"] >= 0 for f in figures.values())
    assert "| task-0 |" in capsys.readouterr().out


def test_training_embeds_the_camera_the_retrieval_encoder_names(
    demos_dir: Path, tmp_path: Path
) -> None:
    """The training neighbours are found as the server finds them: by the wrist camera's
    frames for an encoder on the wrist (cached under its own id), the top's otherwise."""
    from model.data import encode_retrieval, load_demos
    from model.encoders import OnCamera

    top, wrist = TinyEncoder(), OnCamera(TinyEncoder(), "wrist")  # type: ignore[arg-type]
    by_top = load_demos(demos_dir, top, SIDE, tmp_path / "cache")
    by_wrist = load_demos(demos_dir, wrist, SIDE, tmp_path / "cache")
    with np.load(by_wrist[0].path, allow_pickle=False) as npz:
        frames = [npz[key] for key in schema.IMAGE_KEYS]
    by_wrist_expected = encode_retrieval({"top": frames[2]}, top)
    np.testing.assert_array_equal(by_wrist[0].retrieval, by_wrist_expected)
    np.testing.assert_array_equal(by_top[0].retrieval, encode_retrieval({"top": frames[0]}, top))
    assert not np.array_equal(by_top[0].retrieval, by_wrist[0].retrieval)


def test_context_use_scores_the_lambda_sweep_from_one_forward_pass(
    demos_dir: Path, tmp_path: Path
) -> None:
    from experiments.context_use import measure

    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=4)
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    data = training_set(demos, primed, train_config())
    data.refresh_features(primed.model, progress=False)
    result = measure(primed, None, data, None, np.arange(20), (0.0, 10.0, 1e6))
    # lambda 0 is the neighbour alone; the checkpoint's own lambda (10) is the deployed row;
    # a huge lambda is the network alone
    assert result["ricl, lambda=0"]["chunk_l1"] == pytest.approx(result["1-NN"]["chunk_l1"])
    assert result["ricl, lambda=10"] == pytest.approx(result["ricl"])
    assert result["ricl, lambda=1e+06"]["chunk_l1"] == pytest.approx(
        result["ricl, no interp."]["chunk_l1"], rel=1e-4
    )
    assert result["ricl, lambda=0"]["chunk_l1"] != pytest.approx(result["ricl"]["chunk_l1"])


def test_a_residual_ricl_primed_from_a_base_starts_as_retrieve_and_play(
    demos_dir: Path, tmp_path: Path
) -> None:
    base_config = RiclConfig(**{**TINY.__dict__, "num_neighbours": 0, "interpolation": False})
    quick(tmp_path / "base", demos_dir, tmp_path / "cache", steps=2, config=base_config)
    residual = RiclConfig(**{**TINY.__dict__, "chunk_residual": True})
    start = quick(tmp_path / "start", demos_dir, tmp_path / "cache", steps=0, config=residual,
                  init_from=tmp_path / "base", heads="chunk")  # fmt: skip
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    predictor = Predictor(start, head="chunk")  # 0 steps: the network as initialised
    queries, neighbours = _queries(demos, predictor)
    actions = start.norm.actions
    for result, near in zip(predictor.predict(queries, neighbours), neighbours, strict=True):
        replayed = actions.unnormalize(np.clip(actions.normalize(near[0].actions), -1.0, 1.0))
        np.testing.assert_allclose(result.actions, replayed, atol=1e-5)
    assert start.config.chunk_residual
    trained = quick(tmp_path / "trained", demos_dir, tmp_path / "cache", steps=4,
                    config=residual, init_from=tmp_path / "base", heads="chunk")  # fmt: skip
    assert load_checkpoint(tmp_path / "trained").config.chunk_residual
    assert trained.model.chunk_head[-1].weight.abs().max() > 0  # it learned a correction


def test_the_served_chunk_is_the_interpolation_of_the_network_and_the_neighbour(
    demos_dir: Path, tmp_path: Path
) -> None:
    ckpt = quick(tmp_path / "ricl", demos_dir, tmp_path / "cache", steps=2, heads="chunk")
    predictor = Predictor(ckpt, head="chunk")
    demos = load_demos(demos_dir, TinyEncoder(), SIDE, tmp_path / "cache")
    queries, neighbours = _queries(demos, predictor)
    for found in neighbours:  # _queries' nearest is at distance 0: w = 1 would mix nothing
        found[0].distance = 0.3 * ckpt.meta.d_max
    results = predictor.predict(queries, neighbours)
    context, _ = predictor._context(queries, neighbours)
    network = ckpt.model.predict_chunk(context).numpy()
    for i, result in enumerate(results):
        nearest = context.neighbour_chunks[i, 0].numpy()
        w = result.interpolation_weight
        mixed = np.clip(w * nearest + (1 - w) * network[i], -1.0, 1.0)
        np.testing.assert_allclose(result.actions, ckpt.norm.actions.unnormalize(mixed), atol=1e-6)
        assert result.differs_from_neighbour == pytest.approx(np.abs(network[i] - nearest).mean())
        assert 0.0 < w < 1.0


def test_a_relative_head_trains_alone_onto_a_ricl_vla(demos_dir: Path, tmp_path: Path) -> None:
    quick(tmp_path / "ricl", demos_dir, tmp_path / "cache", steps=2)
    relative = RiclConfig(**{**TINY.__dict__, "chunk_head": "relative"})
    trained = quick(tmp_path / "rel", demos_dir, tmp_path / "cache", steps=4, config=relative,
                    init_from=tmp_path / "ricl", heads="chunk")  # fmt: skip
    assert load_checkpoint(tmp_path / "rel").config.chunk_head == "relative"
    before, after = weights(tmp_path / "ricl"), weights(tmp_path / "rel")
    learned = {name for name in after if name.startswith("relative_head.")}
    assert learned and all(name not in before for name in learned)
    for name, value in before.items():  # the transformer, token head and front end as they were
        torch.testing.assert_close(after[name], value, msg=name)
    assert trained.model.relative_head.out[-1].weight.abs().max() > 0  # it moved off replay
    assert trained.meta.training["last_50"]["chunk_l1"] > 0
