"""The policy's own visual front end: a small CNN per camera, learned with the action loss.

Frozen ImageNet features locate a 2 cm block only to 5-7 cm, a small CNN with a
spatial softmax trained from pixels to 0.3-0.4 cm (../shared/notes/capability-probe.md).
So the policy reads pixels, as robomimic and Diffusion Policy do (and π0-FAST trains
its vision tower), while retrieval keeps the frozen encoder (RICL keeps DINOv2 frozen).

Per camera: four convolutions (5x5 and 3x3, stride 4 in all) with ReLU, then a 1x1
convolution to ``keypoints`` maps, each turned into an expected (x, y) by a spatial
softmax (Levine et al. 2016), and the last feature map's channel means. The camera's
feature vector is [x_1..x_K, y_1..y_K, means] (``feature_dim``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# Random-shift augmentation: pad and crop back (DrQ, Diffusion Policy). Small: the cameras
# are fixed, and at 96 px a 4 px shift moves the table by ~3 cm, more than a grasp allows.
SHIFT_PIXELS = 2


class SpatialSoftmax(nn.Module):
    """(N, K, H, W) maps -> (N, 2K) expected coordinates in [-1, 1], learned temperature."""

    def __init__(self) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        n, k, h, w = maps.shape
        weights = F.softmax(maps.flatten(2).float() / self.log_temperature.exp(), dim=-1)
        weights = weights.view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device)
        y = (weights.sum(3) * ys).sum(2)
        x = (weights.sum(2) * xs).sum(2)
        return torch.cat([x, y], dim=1)


def _conv(cin: int, cout: int, kernel: int, stride: int) -> list[nn.Module]:
    # No normalisation layer, ReLU: GroupNorm + GELU made the front end 9x slower to train
    # here (measured, bf16, 1 thread: 951 vs 101 images/s) and four layers train without.
    conv = nn.Conv2d(cin, cout, kernel, stride, kernel // 2)
    nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
    nn.init.zeros_(conv.bias)
    return [conv, nn.ReLU(inplace=True)]


class CameraEncoder(nn.Module):
    def __init__(self, width: int, keypoints: int) -> None:
        super().__init__()
        self.body = nn.Sequential(  # narrow and strided early: most of the cost is at S/2
            *_conv(3, width // 2, 5, 2),
            *_conv(width // 2, width, 3, 2),
            *_conv(width, 2 * width, 3, 1),
            *_conv(2 * width, 2 * width, 3, 1),
        )
        self.keypoint_maps = nn.Conv2d(2 * width, keypoints, 1)
        self.softmax = SpatialSoftmax()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fmap = self.body(x)
        points = self.softmax(self.keypoint_maps(fmap))
        return torch.cat([points, fmap.float().mean(dim=(2, 3))], dim=1)


class VisualFrontEnd(nn.Module):
    """(N, cameras, S, S, 3) uint8 images -> (N, cameras, feature_dim) float features."""

    def __init__(self, cameras: int, width: int, keypoints: int) -> None:
        super().__init__()
        self.encoders = nn.ModuleList(CameraEncoder(width, keypoints) for _ in range(cameras))
        self.feature_dim = 2 * keypoints + 2 * width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.stack([self.camera(images, c) for c in range(len(self.encoders))], dim=1)

    def camera(self, images: torch.Tensor, camera: int) -> torch.Tensor:
        """(N, cameras, S, S, 3) uint8 -> (N, feature_dim): one camera's features alone."""
        x = images[:, camera].permute(0, 3, 1, 2).float() / 255.0 - 0.5  # (N, 3, S, S)
        return self.encoders[camera](x.contiguous(memory_format=torch.channels_last))


def random_shift(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Shift each (N, cams, S, S, 3) uint8 image by up to SHIFT_PIXELS, edges replicated."""
    n, cams, size = images.shape[:3]
    flat = images.reshape(n * cams, size, size, 3).permute(0, 3, 1, 2).float()
    padded = F.pad(flat, (SHIFT_PIXELS,) * 4, mode="replicate")
    offsets = torch.randint(0, 2 * SHIFT_PIXELS + 1, (n * cams, 2), generator=generator)
    crops = [padded[i, :, y : y + size, x : x + size] for i, (y, x) in enumerate(offsets.tolist())]
    shifted = torch.stack(crops).permute(0, 2, 3, 1).to(torch.uint8)
    return shifted.reshape(images.shape)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3): aspect kept, centred, black padding.

    Antialiased bilinear (torch), the one resize the front end sees in training and
    serving alike; ~30x faster here than the store's numpy resize."""
    frames = np.asarray(frames)
    t, h, w = frames.shape[:3]
    if (h, w) == (size, size):
        return np.ascontiguousarray(frames, dtype=np.uint8)
    scale = size / max(h, w)
    new_h, new_w = max(1, round(h * scale)), max(1, round(w * scale))
    x = torch.from_numpy(np.array(frames)).permute(0, 3, 1, 2).float()  # a writable copy
    x = F.interpolate(x, size=(new_h, new_w), mode="bilinear", antialias=True, align_corners=False)
    out = np.zeros((t, size, size, 3), dtype=np.uint8)
    top, left = (size - new_h) // 2, (size - new_w) // 2
    resized = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    out[:, top : top + new_h, left : left + new_w] = resized
    return out


def prepare_images(images: list[np.ndarray], size: int) -> np.ndarray:
    """Per camera (T, H, W, 3) uint8 frames -> (T, cameras, size, size, 3), resized with pad."""
    return np.stack([resize_frames(im, size) for im in images], axis=1)
