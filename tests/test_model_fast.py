"""FAST tokenizer and quantile normalisation."""

from __future__ import annotations

import numpy as np
import pytest

from model.fast import FastTokenizer
from model.normalize import NormStats, QuantileStats


def smooth_chunks(n: int, horizon: int = 15, dim: int = 8, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    freq = rng.uniform(0.1, 1.0, (n, 1, dim))
    phase = rng.uniform(0, 2 * np.pi, (n, 1, dim))
    return (0.9 * np.sin(2 * np.pi * freq * t + phase)).astype(np.float32)


@pytest.fixture(scope="module")
def tokenizer() -> FastTokenizer:
    return FastTokenizer.fit(smooth_chunks(400), scale=10.0, vocab_size=512)


def test_round_trip_within_quantisation_bound(tokenizer: FastTokenizer) -> None:
    chunks = smooth_chunks(200, seed=1)
    errors = []
    for chunk in chunks:
        coefficients = tokenizer.integers(chunk)
        if coefficients.min() == tokenizer.min_value or coefficients.max() == tokenizer.max_value:
            continue  # clamped: outside the fitted range, the bound does not apply
        result = tokenizer.decode(tokenizer.encode(chunk))
        assert result.ok, result.problem
        errors.append(np.abs(result.chunk - chunk).max())
    assert len(errors) > 150
    assert max(errors) <= tokenizer.error_bound() + 1e-6
    assert max(errors) > 0  # it is lossy: the test would catch a decoder returning its input


def test_compresses_smooth_chunks(tokenizer: FastTokenizer) -> None:
    lengths = [len(tokenizer.encode(c)) for c in smooth_chunks(100, seed=2)]
    assert np.mean(lengths) < 15 * 8 / 2


def test_clamps_both_ends(tokenizer: FastTokenizer) -> None:
    huge = np.full((15, 8), 50.0, dtype=np.float32)
    for chunk in (huge, -huge):
        result = tokenizer.decode(tokenizer.encode(chunk))
        assert result.ok and result.chunk.shape == (15, 8)
        bound = (tokenizer.max_value if chunk[0, 0] > 0 else tokenizer.min_value) / 10.0
        # the DC coefficient is clamped to the fitted range, so the mean follows it
        assert np.sign(result.chunk.mean()) == np.sign(chunk[0, 0])
        assert abs(result.chunk.mean() * np.sqrt(15)) <= abs(bound) + 1e-4


@pytest.mark.parametrize("ids", [[], [0], [999_999], [-3, 1, 2]])
def test_malformed_tokens_are_shaped_and_reported(tokenizer: FastTokenizer, ids: list[int]) -> None:
    result = tokenizer.decode(ids)
    assert result.chunk.shape == (15, 8) and result.chunk.dtype == np.float32
    assert not result.ok and result.problem


def test_truncated_sequence_keeps_the_low_frequencies(tokenizer: FastTokenizer) -> None:
    chunk = smooth_chunks(1, seed=3)[0]
    ids = tokenizer.encode(chunk)
    result = tokenizer.decode(ids[: max(1, len(ids) // 2)])
    assert not result.ok
    assert np.abs(result.chunk - chunk).mean() < np.abs(chunk).mean()  # not zeros, not noise


def test_save_load_identical(tokenizer: FastTokenizer, tmp_path) -> None:
    tokenizer.save(tmp_path / "fast")
    loaded = FastTokenizer.load(tmp_path / "fast")
    for chunk in smooth_chunks(20, seed=4):
        ids = tokenizer.encode(chunk)
        assert loaded.encode(chunk) == ids
        np.testing.assert_array_equal(loaded.decode(ids).chunk, tokenizer.decode(ids).chunk)


def test_quantile_normalisation(tmp_path) -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(size=(1000, 8)) * np.arange(1, 9)
    values[:, 7] = 1.0  # a dimension that never moves
    stats = QuantileStats.fit(values)
    normed = stats.normalize(values)
    assert normed.min() >= -1 and normed.max() <= 1
    assert np.all(normed[:, 7] == 0.0)  # constant: the midpoint, no division by zero
    inside = (values[:, :7] > stats.q01[:7]) & (values[:, :7] < stats.q99[:7])
    back = stats.unnormalize(normed)
    np.testing.assert_allclose(back[:, 7], 1.0)
    np.testing.assert_allclose(back[:, :7][inside], values[:, :7][inside], rtol=1e-5, atol=1e-5)
    norm = NormStats(stats, stats)
    norm.save(tmp_path / "n.json")
    assert NormStats.load(tmp_path / "n.json") == norm
