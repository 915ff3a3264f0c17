"""Resize-with-pad in numpy, as openpi and RICL do before the encoder."""

from __future__ import annotations

import numpy as np


def _bilinear(image: np.ndarray, height: int, width: int) -> np.ndarray:
    src_h, src_w = image.shape[:2]
    ys = (np.arange(height) + 0.5) * (src_h / height) - 0.5
    xs = (np.arange(width) + 0.5) * (src_w / width) - 0.5
    ys = np.clip(ys, 0, src_h - 1)
    xs = np.clip(xs, 0, src_w - 1)
    y0 = np.floor(ys).astype(np.int64)
    x0 = np.floor(xs).astype(np.int64)
    y1 = np.minimum(y0 + 1, src_h - 1)
    x1 = np.minimum(x0 + 1, src_w - 1)
    wy = (ys - y0)[:, None, None]
    wx = (xs - x0)[None, :, None]
    img = image.astype(np.float32)
    top = img[y0][:, x0] * (1 - wx) + img[y0][:, x1] * wx
    bottom = img[y1][:, x0] * (1 - wx) + img[y1][:, x1] * wx
    return top * (1 - wy) + bottom * wy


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
