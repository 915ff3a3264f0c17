"""Resize-with-pad in numpy, as openpi and RICL do before the encoder."""

from __future__ import annotations

import numpy as np


def _bilinear(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, C) -> (height, width, C) float32, bilinear with half-pixel centres (as torch's
    align_corners=False), edges clamped. Separable: across the columns on every source row
    once, then down the rows; each row is a flat (W * C) line, so the gathers stay 2-D.
    In float32, which rounds to the same uint8 as float64 on all but ~1e-5 of sim pixels
    (off by one there) at a fifth of the time."""
    src_h, src_w, channels = image.shape
    y0, y1, wy = _taps(src_h, height)
    x0, x1, wx = _taps(src_w, width)
    lanes = np.arange(channels)
    flat = image.reshape(src_h, src_w * channels)
    wx = np.repeat(wx, channels)
    left = np.take(flat, (x0[:, None] * channels + lanes).ravel(), axis=1).astype(np.float32)
    right = np.take(flat, (x1[:, None] * channels + lanes).ravel(), axis=1).astype(np.float32)
    left *= 1 - wx
    right *= wx
    left += right  # (src_h, width * channels)
    wy = wy[:, None]
    out = left[y0] * (1 - wy)
    out += left[y1] * wy
    return out.reshape(height, width, channels)


def _taps(source: int, target: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per output position along one axis: the two source indices and the second's weight."""
    centres = np.clip((np.arange(target) + 0.5) * (source / target) - 0.5, 0, source - 1)
    first = np.floor(centres).astype(np.int64)
    second = np.minimum(first + 1, source - 1)
    return first, second, (centres - first).astype(np.float32)


def _area_downscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter by an integer factor first so large images do not alias."""
    h, w = image.shape[:2]
    h, w = h - h % factor, w - w % factor
    blocks = image[:h, :w].reshape(h // factor, factor, w // factor, factor, image.shape[2])
    return blocks.mean(axis=(1, 3))


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """Fit an HxWx3 uint8 image into size x size keeping its aspect ratio, black padding."""
    h, w = image.shape[:2]
    if h == size and w == size:
        return image
    scale = size / max(h, w)
    new_h, new_w = max(1, round(h * scale)), max(1, round(w * scale))
    # Never box-filter a side below its target: a thin image (8x2048) would be left empty.
    factor = min(int(1 / scale), h // new_h, w // new_w) if scale < 0.5 else 1
    source = _area_downscale(image, factor) if factor > 1 else image
    resized = np.clip(np.rint(_bilinear(source, new_h, new_w)), 0, 255).astype(np.uint8)
    out = np.zeros((size, size, image.shape[2]), dtype=np.uint8)
    top, left = (size - new_h) // 2, (size - new_w) // 2
    out[top : top + new_h, left : left + new_w] = resized
    return out


def resize_batch_with_pad(images: np.ndarray, size: int) -> np.ndarray:
    """(N,H,W,3) -> (N,size,size,3); a no-op when already that size."""
    if images.shape[1:3] == (size, size):
        return images
    return np.stack([resize_with_pad(image, size) for image in images])
