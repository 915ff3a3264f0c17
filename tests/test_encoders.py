"""Image encoders: shapes, determinism, specs, and the DINOv2 plug (a tiny random one)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.encoders import Dinov2Encoder, make_encoder, parse_encoder_spec, split_camera
from retrieval_store.encoder import ImageEncoder, retrieval_camera, retrieval_frames


def test_efficientnet_tokens_and_spec_round_trip() -> None:
    encoder = make_encoder("efficientnet-lite0@64")
    assert isinstance(encoder, ImageEncoder)
    images = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    features = encoder.encode(images)
    assert features.shape == (3, 4, 1280) and features.dtype == np.float32
    np.testing.assert_array_equal(features, encoder.encode(images))  # frozen, deterministic
    assert not np.allclose(features[0], features[1])
    assert make_encoder(encoder.encoder_id).encoder_id == encoder.encoder_id
    with pytest.raises(ValueError, match=r"\(N, 64, 64, 3\)"):
        encoder.encode(images[:, :32])


def test_specs() -> None:
    assert parse_encoder_spec("efficientnet-lite0") == ("efficientnet-lite0", None, 224, 2)
    assert parse_encoder_spec("dinov2:/m/d@112/pool8x8") == ("dinov2", "/m/d", 112, 8)
    with pytest.raises(ValueError, match="unknown image encoder"):
        make_encoder("clip")
    assert split_camera("efficientnet-lite0@160/pool2x2/wrist") == (
        "efficientnet-lite0@160/pool2x2",
        "wrist",
    )
    assert split_camera("efficientnet-lite0@160/top") == ("efficientnet-lite0@160/top", "top")
    assert split_camera("dinov2:/models/wrist@224") == ("dinov2:/models/wrist@224", "top")
    with pytest.raises(ValueError, match="CAMERA one of"):
        parse_encoder_spec("efficientnet-lite0@160/pool2x2/left")


def test_an_encoder_on_another_camera_is_the_same_features_under_its_own_id() -> None:
    """Retrieval embeds the wrist camera's frames with a spec ending in /wrist: the same
    network, an id of its own (caches and stored demos are keyed by it), the camera named."""
    top, wrist = make_encoder("efficientnet-lite0@64"), make_encoder("efficientnet-lite0@64/wrist")
    assert retrieval_camera(top) == "top" and retrieval_camera(wrist) == "wrist"
    assert isinstance(wrist, ImageEncoder)
    assert wrist.encoder_id == f"{top.encoder_id}/wrist" != top.encoder_id
    assert make_encoder(wrist.encoder_id).encoder_id == wrist.encoder_id  # ids are specs
    images = np.random.default_rng(2).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(wrist.encode(images), top.encode(images))
    frames = ("top frames", "side frames", "wrist frames")
    assert retrieval_frames(wrist, frames) == "wrist frames"
    assert retrieval_frames(top, frames) == "top frames"


def test_dinov2_from_a_local_directory(tmp_path: Path) -> None:
    import transformers  # the [dinov2] extra, installed by scripts/setup.sh

    config = transformers.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
    )
    transformers.Dinov2Model(config).save_pretrained(tmp_path / "tiny-dinov2")
    encoder = make_encoder(f"dinov2:{tmp_path / 'tiny-dinov2'}@56/pool2x2")
    assert isinstance(encoder, Dinov2Encoder) and isinstance(encoder, ImageEncoder)
    images = np.random.default_rng(1).integers(0, 255, (2, 56, 56, 3), dtype=np.uint8)
    features = encoder.encode(images)
    assert features.shape == (2, 4, 32)
    assert np.isfinite(features).all() and not np.allclose(features[0], features[1])
    with pytest.raises(OSError):
        make_encoder(f"dinov2:{tmp_path / 'missing'}")
