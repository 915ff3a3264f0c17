"""Image encoders: shapes, determinism, specs, and the DINOv2 plug (a tiny random one)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from client.schema import CAMERAS
from model.encoders import Dinov2Encoder, make_encoder, parse_encoder_spec, split_camera
from retrieval_store.encoder import (
    ImageEncoder,
    embed_frames,
    retrieval_camera,
    retrieval_cameras,
    retrieval_frames,
)
from retrieval_store.images import resize_batch_with_pad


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
    assert retrieval_frames(wrist, frames) == {"wrist": "wrist frames"}
    assert retrieval_frames(top, frames) == {"top": "top frames"}


def test_a_thumbnail_is_the_mean_colour_of_each_cell() -> None:
    thumbnail = make_encoder("thumbnail@8/pool2x2")
    images = np.zeros((1, 8, 8, 3), dtype=np.uint8)
    images[0, :4, 4:] = (255, 0, 51)  # the top right cell
    images[0, 4:, :4, 1] = 102  # the bottom left cell, green
    cells = thumbnail.encode(images)[0]
    assert cells.shape == (4, 3) and isinstance(thumbnail, ImageEncoder)
    np.testing.assert_allclose(cells, [[0, 0, 0], [1, 0, 0.2], [0, 0.4, 0], [0, 0, 0]], atol=1e-6)
    with pytest.raises(ValueError, match="must divide"):
        make_encoder("thumbnail@10/pool4x4")


def test_a_composite_encoder_joins_its_cameras_weighted_in_one_vector() -> None:
    """Each part embeds its own camera's frames, scaled by its weight; the id is a spec that
    makes the same encoder; the store and the server see one token of every part's values."""
    spec = "thumbnail@8/pool2x2/wrist+thumbnail@8/pool1x1*3+thumbnail@4/pool1x1/side*0.5"
    composite = make_encoder(spec)
    assert composite.encoder_id == spec and make_encoder(spec).encoder_id == spec
    assert retrieval_cameras(composite) == ("wrist", "top", "side")
    assert (composite.tokens_per_image, composite.token_dim, composite.image_size) == (1, 18, 8)
    rng = np.random.default_rng(3)
    frames = {c: rng.integers(0, 255, (2, 8, 8, 3), dtype=np.uint8) for c in CAMERAS}
    features = embed_frames(composite, retrieval_frames(composite, [frames[c] for c in CAMERAS]))
    assert features.shape == (2, 1, 18)
    np.testing.assert_allclose(features[:, 0, :12], frames["wrist"].reshape(2, 2, 4, 2, 4, 3)
                               .mean((2, 4)).reshape(2, 12) / 255, rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(
        features[:, 0, 12:15], 3 * frames["top"].mean((1, 2)) / 255, rtol=1e-5
    )
    # a part of another size gets its frames resized (padded) to its own
    side = make_encoder("thumbnail@4/pool1x1").encode(resize_batch_with_pad(frames["side"], 4))
    np.testing.assert_allclose(features[:, 0, 15:], 0.5 * side[:, 0], rtol=1e-5)
    with pytest.raises(TypeError, match="embed_frames"):
        composite.encode(frames["top"])
    for bad, message in (("thumbnail@8+thumbnail@8*x", "bad weight"),
                         ("thumbnail@8+thumbnail@8*-1", "positive weight")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            make_encoder(bad)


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
