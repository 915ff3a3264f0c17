"""The frozen retrieval encoder through ONNX Runtime: the torch encoder's features, faster.

The torch module (``EfficientNetLite0Encoder.features``: uint8 pixels in, pooled feature
tokens out) is exported once to an ONNX file cached on disk, keyed by the weights, the
image size, the grid and the torch version, and run by ONNX Runtime's CPU provider. The
encoder id stays the torch one: the features agree to ~1e-5 (tests/test_encoders.py), so
stored embeddings and a checkpoint's d_max remain valid. Training keeps the torch path.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from model.encoders import EfficientNetLite0Encoder, check_batch

CACHE_ENV = "RICL_MODEL_CACHE"


def available() -> bool:
    """Whether onnxruntime (and onnx, for the export) can be imported."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    """$RICL_MODEL_CACHE, else ~/.cache/ricl-serve/onnx (the temp folder if home is read-only)."""
    env = os.environ.get(CACHE_ENV)
    folder = Path(env) if env else Path.home() / ".cache" / "ricl-serve" / "onnx"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        folder = Path(tempfile.gettempdir()) / "ricl-serve-onnx"
        folder.mkdir(parents=True, exist_ok=True)
    return folder


def _weights_digest(module: torch.nn.Module) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def adaptive_bins(size: int, grid: int) -> list[tuple[int, int]]:
    """The [start, end) rows of each of `grid` bins, as adaptive average pooling cuts them."""
    return [((i * size) // grid, -((-(i + 1) * size) // grid)) for i in range(grid)]


class _Features(torch.nn.Module):
    """Pixels -> pooled tokens with the pooling bins fixed at export (the exporter cannot
    trace adaptive pooling over a map whose size it does not know)."""

    def __init__(self, encoder: EfficientNetLite0Encoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.net = encoder._net  # registered, so the export sees the weights
        example = torch.zeros(1, encoder.image_size, encoder.image_size, 3, dtype=torch.uint8)
        with torch.no_grad():
            _, _, height, width = encoder.feature_map(example).shape
        self.bins = [
            (r, c)
            for r in adaptive_bins(height, encoder.grid)
            for c in adaptive_bins(width, encoder.grid)
        ]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        fmap = self.encoder.feature_map(images)
        tokens = [fmap[:, :, r0:r1, c0:c1].mean(dim=(2, 3)) for (r0, r1), (c0, c1) in self.bins]
        return torch.stack(tokens, dim=1)  # (B, grid * grid, 1280), row-major like torch's


def export(encoder: EfficientNetLite0Encoder, folder: Path | None = None) -> Path:
    """The encoder's ONNX file, exported on first use (atomically) and reused after."""
    folder = folder or cache_dir()
    key = (
        f"{_weights_digest(encoder._net)}-s{encoder.image_size}-g{encoder.grid}-{torch.__version__}"
    )
    path = folder / f"efficientnet-lite0-{key}.onnx"
    if path.is_file():
        return path
    example = torch.zeros(1, encoder.image_size, encoder.image_size, 3, dtype=torch.uint8)
    staging = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with contextlib.redirect_stdout(None), warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notes on constant folding
        torch.onnx.export(
            _Features(encoder).eval(),
            (example,),
            str(staging),
            input_names=["images"],
            output_names=["features"],
            dynamic_axes={"images": {0: "batch"}, "features": {0: "batch"}},
            opset_version=17,
            dynamo=False,
        )
    os.replace(staging, path)
    return path


class OnnxEfficientNetLite0Encoder:
    """EfficientNet-Lite0 features from ONNX Runtime (same id, shapes and values as torch)."""

    token_dim = EfficientNetLite0Encoder.token_dim
    runtime = "onnxruntime"

    def __init__(self, image_size: int = 224, grid: int = 2, threads: int | None = None) -> None:
        import onnxruntime as ort

        reference = EfficientNetLite0Encoder(image_size=image_size, grid=grid)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self._session = ort.InferenceSession(
            str(export(reference)), options, providers=["CPUExecutionProvider"]
        )
        self.image_size = image_size
        self.grid = grid
        self.tokens_per_image = reference.tokens_per_image
        self.encoder_id = reference.encoder_id

    def encode(self, images: np.ndarray, batch_size: int = 16) -> np.ndarray:
        check_batch(images, self.image_size)
        parts = [
            self._session.run(None, {"images": np.ascontiguousarray(images[i : i + batch_size])})[0]
            for i in range(0, len(images), batch_size)
        ]
        if not parts:
            return np.empty((0, self.tokens_per_image, self.token_dim), dtype=np.float32)
        return np.concatenate(parts).astype(np.float32, copy=False)
