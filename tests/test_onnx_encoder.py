"""The retrieval encoder through ONNX Runtime agrees with torch, and its export is cached."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model import onnx_encoder
from model.encoders import make_encoder
from retrieval_store.encoder import ImageEncoder, retrieval_embedding

SIZE = 96


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("onnx-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(onnx_encoder.CACHE_ENV, str(folder))
        yield folder


@pytest.fixture(scope="module")
def encoders(cache: Path):
    return make_encoder(f"efficientnet-lite0@{SIZE}"), make_encoder(
        f"efficientnet-lite0@{SIZE}", runtime="onnxruntime"
    )


def scene_like_images(count: int) -> np.ndarray:
    """Smooth colour fields with a few blocks: closer to sim frames than white noise."""
    rng = np.random.default_rng(0)
    grid = np.linspace(0, 1, SIZE, dtype=np.float32)
    images = np.empty((count, SIZE, SIZE, 3), dtype=np.uint8)
    for i in range(count):
        base = rng.uniform(40, 200, 3) + 50 * np.sin(6 * grid[:, None, None] + rng.uniform(0, 6))
        frame = np.broadcast_to(base, (SIZE, SIZE, 3)).copy()
        for _ in range(3):
            x, y = rng.integers(0, SIZE - 12, 2)
            frame[y : y + 12, x : x + 12] = rng.uniform(0, 255, 3)
        images[i] = np.clip(frame, 0, 255)
    return images


def test_onnx_features_equal_torch_features(encoders) -> None:
    reference, fast = encoders
    assert isinstance(fast, ImageEncoder)
    assert fast.runtime == "onnxruntime" and reference.runtime == "torch"
    assert fast.encoder_id == reference.encoder_id  # stored embeddings stay valid
    noise = np.random.default_rng(1).integers(0, 255, (5, SIZE, SIZE, 3), dtype=np.uint8)
    for images in (scene_like_images(7), noise):
        expected, got = reference.encode(images), fast.encode(images)
        assert got.shape == expected.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, atol=1e-4, rtol=1e-4)
        a, b = retrieval_embedding(expected), retrieval_embedding(got)
        cosine = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        assert cosine.min() > 0.99999
    assert fast.encode(noise[:0]).shape == (0, 4, 1280)
    with pytest.raises(ValueError, match=rf"\(N, {SIZE}, {SIZE}, 3\)"):
        fast.encode(noise[:, :32])


def test_the_export_is_made_once_and_reused(encoders, cache: Path) -> None:
    files = list(cache.glob("*.onnx"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = make_encoder(f"efficientnet-lite0@{SIZE}", runtime="onnxruntime")
    assert list(cache.glob("*.onnx")) == files and files[0].stat().st_mtime_ns == stamp
    assert not list(cache.glob(".*.tmp"))  # no staging file left behind
    images = scene_like_images(2)
    np.testing.assert_array_equal(again.encode(images), encoders[1].encode(images))


@pytest.mark.parametrize(("size", "grid"), [(5, 2), (7, 2), (7, 3), (4, 4), (3, 2), (10, 3)])
def test_static_bins_pool_like_adaptive_average_pooling(size: int, grid: int) -> None:
    fmap = torch.randn(2, 3, size, size)
    bins = onnx_encoder.adaptive_bins(size, grid)
    pooled = torch.stack(
        [torch.stack([fmap[:, :, r0:r1, c0:c1].mean((2, 3)) for c0, c1 in bins], -1)
         for r0, r1 in bins], -2,
    )  # fmt: skip
    torch.testing.assert_close(pooled, F.adaptive_avg_pool2d(fmap, grid))


def test_runtime_choices_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown encoder runtime"):
        make_encoder("efficientnet-lite0@64", runtime="tensorrt")
    with pytest.raises(ValueError, match="EfficientNet-Lite0 only"):
        make_encoder("dinov2:/models/x@224", runtime="onnxruntime")
