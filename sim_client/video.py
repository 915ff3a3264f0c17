"""Episode videos: the three cameras side by side, as .gif or .mp4 (imageio)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from client import schema

STATUS_BAR = 6  # pixels: a strip under the frame, one cell per waypoint, green once reached
REACHED = np.array([40, 170, 60], np.uint8)
NOT_REACHED = np.array([70, 70, 70], np.uint8)


def tile(obs: dict, cameras: Sequence[str] = schema.IMAGE_KEYS) -> np.ndarray:
    """The chosen camera images of one observation, left to right."""
    return np.concatenate([np.asarray(obs[key], np.uint8) for key in cameras], axis=1)


def with_status(frame: np.ndarray, reached: Sequence[bool]) -> np.ndarray:
    """Add a strip under `frame` with one cell per waypoint (green once reached)."""
    bar = np.empty((STATUS_BAR, frame.shape[1], 3), np.uint8)
    bar[:] = NOT_REACHED
    if reached:
        edges = np.linspace(0, frame.shape[1], len(reached) + 1).astype(int)
        for k, hit in enumerate(reached):
            bar[:, edges[k] + 1 : edges[k + 1] - 1] = REACHED if hit else NOT_REACHED
    return np.concatenate([frame, bar], axis=0)


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float = 15.0) -> Path:
    """Write frames (H,W,3 uint8) as a gif or an mp4, chosen by the file suffix."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    elif path.suffix == ".mp4":
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7) as writer:
            for frame in frames:
                writer.append_data(frame)
    else:
        raise ValueError(f"video must be .gif or .mp4, got {path.name}")
    return path
