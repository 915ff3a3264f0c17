"""Single frames out of a stored demo's compressed npz without inflating the whole array.

A 300-step camera array at 224x224 is 45 MB inflated; a thumbnail needs a few frames.
The member is inflated as a stream and read forward to each wanted frame, so memory is
one frame and the work stops at the last frame asked for.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format


def read_frames(npz_path: Path, member: str, steps: Sequence[int]) -> list[np.ndarray]:
    """Frames `steps` (each < T) of the (T, H, W, C) uint8 array `member` in `npz_path`,
    in the order asked."""
    with zipfile.ZipFile(npz_path) as archive, archive.open(f"{member}.npy") as stream:
        shape, fortran_order, dtype = _read_header(stream)
        if dtype != np.uint8 or fortran_order or len(shape) != 4:
            raise ValueError(f"{member} in {npz_path} is not a (T, H, W, C) uint8 array")
        frame_shape = shape[1:]
        frame_bytes = int(np.prod(frame_shape))
        data_start = stream.tell()
        found: dict[int, np.ndarray] = {}
        for step in sorted(set(steps)):
            if not 0 <= step < shape[0]:
                raise IndexError(f"step {step} outside 0..{shape[0] - 1}")
            stream.seek(data_start + step * frame_bytes)  # forward only: inflates the gap
            raw = stream.read(frame_bytes)
            if len(raw) != frame_bytes:
                raise ValueError(f"{member} in {npz_path} is truncated at step {step}")
            found[step] = np.frombuffer(raw, dtype=np.uint8).reshape(frame_shape)
    return [found[step] for step in steps]


def _read_header(stream: zipfile.ZipExtFile) -> tuple[tuple[int, ...], bool, np.dtype]:
    version = npy_format.read_magic(stream)
    if version == (1, 0):
        return npy_format.read_array_header_1_0(stream)
    if version == (2, 0):
        return npy_format.read_array_header_2_0(stream)
    raise ValueError(f"unsupported .npy format version {version}")
