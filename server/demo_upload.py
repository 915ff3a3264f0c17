"""Turn an upload body (openpi msgpack or .npz) into a validated Demo."""

from __future__ import annotations

import io
import zipfile
import zlib
from typing import Any

import numpy as np

from client import schema
from client.wire import WireError, unpackb
from retrieval_store.demo import Demo, DemoError, validate_demo

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
NPZ_TYPES = ("application/x-npz", "application/npz", "application/zip")


# The most an .npz upload may inflate to: a 3000-step demo of three 224x224 cameras is ~1.4 GB.
MAX_NPZ_UNCOMPRESSED_BYTES = 4 * 2**30


def _check_npz_members(archive: zipfile.ZipFile, max_uncompressed: int) -> None:
    """Refuse zip bombs and .npy headers that claim more data than their member holds.

    np.load allocates the array a header describes before reading its data, so a
    tiny member claiming shape (10**12,) would raise MemoryError (or eat the RAM).
    """
    total = sum(info.file_size for info in archive.infolist())
    if total > max_uncompressed:
        raise DemoError(f"the .npz inflates to {total} bytes; the limit is {max_uncompressed}")
    for info in archive.infolist():
        if not info.filename.endswith(".npy"):
            continue
        with archive.open(info) as member:
            version = np.lib.format.read_magic(member)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(member)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(member)
            else:
                raise DemoError(f"{info.filename}: unsupported .npy format version {version}")
        needed = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if needed > info.file_size:
            raise DemoError(
                f"{info.filename} claims shape {shape} ({needed} bytes) but holds "
                f"{info.file_size} bytes"
            )


def _read_npz(body: bytes, max_uncompressed: int = MAX_NPZ_UNCOMPRESSED_BYTES) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(io.BytesIO(body)) as archive:
            _check_npz_members(archive, max_uncompressed)
        with np.load(io.BytesIO(body), allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except DemoError:
        raise
    except (
        ValueError,
        OSError,
        EOFError,
        zipfile.BadZipFile,
        zlib.error,  # corrupt deflate stream
        NotImplementedError,  # compression method zipfile cannot read
        RuntimeError,  # encrypted member
    ) as exc:
        # allow_pickle=False makes object arrays fail here, as they should.
        raise DemoError(f"not a readable .npz file (np.savez, no object arrays): {exc}") from exc


def _read_msgpack(body: bytes) -> dict[str, Any]:
    try:
        payload = unpackb(body)
    except WireError as exc:
        raise DemoError(str(exc)) from exc
    if not isinstance(payload, dict):
        raise DemoError("a msgpack demo must be a map of key -> array")
    return payload


def parse_demo_body(
    body: bytes, content_type: str, max_steps: int, max_image_side: int = 2048
) -> tuple[Demo, str | None]:
    """Decode and validate; returns the demo and its optional prompt."""
    kind = content_type.split(";")[0].strip().lower()
    if kind in MSGPACK_TYPES:
        payload = _read_msgpack(body)
    elif kind in NPZ_TYPES or (kind in ("", "application/octet-stream") and body[:2] == b"PK"):
        payload = _read_npz(body)
    else:
        raise DemoError(
            f"unsupported Content-Type {content_type!r}: send application/msgpack "
            "(openpi encoding) or application/x-npz"
        )
    missing = [key for key in schema.DEMO_KEYS if key not in payload]
    if missing:
        raise DemoError(f"demo is missing {missing}; a demo needs {list(schema.DEMO_KEYS)}")
    for key in schema.DEMO_KEYS:
        if not isinstance(payload[key], np.ndarray):
            raise DemoError(f"{key} must be an array, got {type(payload[key]).__name__}")
    demo = validate_demo(
        top_image=payload[schema.TOP_IMAGE],
        side_image=payload[schema.SIDE_IMAGE],
        wrist_image=payload[schema.WRIST_IMAGE],
        state=payload[schema.STATE],
        actions=payload[schema.ACTIONS],
        max_length=max_steps,
        max_image_side=max_image_side,
    )
    prompt = payload.get(schema.PROMPT)
    if isinstance(prompt, np.ndarray) and prompt.dtype.kind == "U" and prompt.size == 1:
        prompt = str(prompt.item())
    return demo, prompt if isinstance(prompt, str) else None
