"""Training on synthetic demo folders: caching, neighbours, overfitting, determinism, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from model.batch import collate
from model.checkpoint import load_checkpoint
from model.data import load_demos, training_neighbours
from model.inference import Predictor
from model.model import RiclConfig
from model.testing import TinyEncoder, write_synthetic_demos
from model.train import TrainConfig, calibrate, finetune, main, nll_by_lambda, prime, training_set

TINY = RiclConfig(d_model=32, n_layers=2, n_heads=2, prompt_encoder="learned")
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


def quick(
    out: Path,
    demos_dir: Path,
    cache: Path,
    steps: int,
    resume: bool = False,
    config: RiclConfig = TINY,
    seed: int = 0,
):
    encoder = TinyEncoder()
    train = TrainConfig(
        epochs=3,
        batch_size=8,
        lr=3e-3,
        warmup_steps=2,
        checkpoint_every=2,
        max_steps=steps,
        seed=seed,
    )
    return prime(
        demos_dir,
        out,
        encoder,
        encoder.encoder_id,
        config,
        train,
        cache_dir=cache,
        resume=resume,
        progress=False,
        **FAST,
    )


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "model.safetensors"))


def test_features_are_computed_once_and_cached(demos_dir: Path, tmp_path: Path) -> None:
    encoder = CountingEncoder()
    first = load_demos(demos_dir, encoder, tmp_path / "cache")
    steps = sum(d.length for d in first)
    assert encoder.images_encoded == 3 * steps
    second = load_demos(demos_dir, encoder, tmp_path / "cache")
    assert encoder.images_encoded == 3 * steps  # nothing re-encoded
    np.testing.assert_array_equal(first[0].features, second[0].features)
    assert first[0].features.shape == (first[0].length, 3, 4, 8)


def test_neighbours_come_from_other_demos_of_the_same_task(demos_dir: Path, tmp_path) -> None:
    demos = load_demos(demos_dir, TinyEncoder(), tmp_path / "cache")
    found = training_neighbours(demos, 4)
    own = np.repeat(np.arange(len(demos)), [d.length for d in demos])
    assert (found.demo != own[:, None]).all()
    task = np.array([demos[i].task_id for i in own])
    neighbour_task = np.array([[demos[j].task_id for j in row] for row in found.demo])
    assert (neighbour_task == task[:, None]).all()
    assert (np.diff(found.distance, axis=1) >= 0).all()  # nearest first


def test_tiny_model_overfits(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=1, demos_per_task=2, steps=8)
    config = RiclConfig(
        d_model=32, n_layers=2, n_heads=2, prompt_encoder="learned", interpolation=False
    )
    train = TrainConfig(epochs=120, batch_size=8, lr=1e-2, warmup_steps=5, checkpoint_every=10_000)
    encoder = TinyEncoder()
    ckpt = prime(
        demos_dir,
        tmp_path / "ckpt",
        encoder,
        encoder.encoder_id,
        config,
        train,
        cache_dir=tmp_path / "cache",
        progress=False,
        **FAST,
    )
    assert ckpt.meta.training["loss_last_50"] < 0.1
    # teacher-forced token accuracy on the training queries
    from model.train import training_set

    demos = load_demos(demos_dir, encoder, tmp_path / "cache")
    data = training_set(demos, ckpt)
    batch = collate([data.sample(r) for r in range(len(data))], ckpt.config, training=True)
    with torch.no_grad():
        predicted = ckpt.model(batch.context).argmax(-1)
    real = ~batch.ignore
    accuracy = (predicted[real] == batch.targets[real]).float().mean()
    assert accuracy > 0.97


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


def test_save_load_gives_identical_outputs(demos_dir: Path, tmp_path: Path) -> None:
    ckpt = quick(tmp_path / "ckpt", demos_dir, tmp_path / "cache", steps=3)
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.meta.d_max == ckpt.meta.d_max and loaded.config == ckpt.config
    assert loaded.meta.encoder_id == TinyEncoder().encoder_id
    demos = load_demos(demos_dir, TinyEncoder(), tmp_path / "cache")
    queries, neighbours = _queries(demos, loaded)
    fresh = Predictor(ckpt).predict(queries, neighbours)
    again = Predictor(loaded).predict(queries, neighbours)
    for x, y in zip(fresh, again, strict=True):
        assert x.tokens == y.tokens
        np.testing.assert_array_equal(x.actions, y.actions)
        assert x.interpolation_weight == y.interpolation_weight
        assert x.actions.shape == (15, 8)


def test_finetune_and_base(demos_dir: Path, tmp_path: Path) -> None:
    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=2)
    encoder = TinyEncoder()
    tuned = finetune(
        demos_dir / "task-0",
        tmp_path / "primed",
        tmp_path / "tuned",
        encoder,
        TrainConfig(epochs=1, batch_size=8, warmup_steps=1, checkpoint_every=100),
        cache_dir=tmp_path / "cache",
        progress=False,
    )
    assert tuned.meta.d_max == primed.meta.d_max  # d_max comes from priming
    assert [s["stage"] for s in tuned.meta.training["stages"]] == ["prime", "finetune"]
    assert tuned.meta.training["stages"][1]["tasks"] == 1
    base = quick(
        tmp_path / "base",
        demos_dir,
        tmp_path / "cache",
        steps=2,
        config=RiclConfig(**{**TINY.__dict__, "num_neighbours": 0, "interpolation": False}),
    )
    demos = load_demos(demos_dir, encoder, tmp_path / "cache")
    queries, _ = _queries(demos, base)
    results = Predictor(base).predict(queries, [[] for _ in queries])
    assert all(r.actions.shape == (15, 8) and r.interpolation_weight == 0.0 for r in results)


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
        ]
    )
    ckpt = load_checkpoint(tmp_path / "cli")
    assert ckpt.meta.encoder_id == "efficientnet-lite0@32/pool2x2"
    assert ckpt.meta.encoder_spec == "efficientnet-lite0@32"
    assert ckpt.config.image_token_dim == 1280
    assert '"step": 2' in capsys.readouterr().out


def _queries(demos, ckpt):
    """A few queries from demo 0 with neighbours from demo 1 (duck-typed like the server's)."""
    from types import SimpleNamespace

    from retrieval_store.demo import action_chunk

    query_demo, other = demos[0], demos[1]
    queries, neighbours = [], []
    for step in (0, 5):
        queries.append(
            SimpleNamespace(
                features=query_demo.features[step].astype(np.float32),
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
                    features=other.features[step + j].astype(np.float32),
                    prompt=other.prompt,
                )
                for j in range(ckpt.config.num_neighbours)
            ]
        )
    return queries, neighbours


def test_calibrate_picks_the_lowest_nll_lambda(demos_dir: Path, tmp_path: Path) -> None:
    primed = quick(tmp_path / "primed", demos_dir, tmp_path / "cache", steps=4)
    assert primed.meta.serve_lambda is None and Predictor(primed).interpolation_lambda == 10.0
    calibrated = calibrate(
        tmp_path / "primed", demos_dir, TinyEncoder(), queries=40, cache_dir=tmp_path / "cache"
    )
    scores = calibrated.meta.training["calibrations"][-1]["nll_per_token_by_lambda"]
    assert len(set(scores.values())) == len(scores)  # lambda changes the objective
    best = min(scores, key=scores.__getitem__)
    assert calibrated.meta.serve_lambda == float(best)
    reloaded = load_checkpoint(tmp_path / "primed")
    assert Predictor(reloaded).interpolation_lambda == float(best)
    assert torch.equal(weights(tmp_path / "primed")["head.weight"], primed.model.head.weight)
    again = calibrate(
        tmp_path / "primed", demos_dir, TinyEncoder(), lambdas=(3.0,), cache_dir=tmp_path / "cache"
    )
    assert again.meta.serve_lambda == 3.0 and len(again.meta.training["calibrations"]) == 2
    reloaded = load_checkpoint(tmp_path / "primed")
    # the score is the interpolated NLL: copies that are always right favour a small lambda
    data = training_set(load_demos(demos_dir, TinyEncoder(), tmp_path / "cache"), reloaded)
    original = data.sample

    def perfect_copies(row: int):
        s = original(row)
        s.copy_tokens = [*s.query_tokens, reloaded.config.eos_id]
        return s

    data.sample = perfect_copies  # type: ignore[method-assign]
    perfect = nll_by_lambda(reloaded, data, np.arange(10), (10.0, 0.5))
    assert perfect[0.5] < perfect[10.0]
