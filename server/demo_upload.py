"""Turn an upload (an openpi msgpack or .npz body, or arrays streamed over gRPC) into a
validated Demo, and store it: the one path REST and gRPC uploads share."""

from __future__ import annotations

import io
import re
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from client import contract, schema
from client.wire import WireError, unpackb
from retrieval_store.demo import Demo, DemoError
from retrieval_store.store import RetrievalStore, StoredDemo

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
NPZ_TYPES = ("application/x-npz", "application/npz", "application/zip")


def inflation_cap(max_steps: int, stored_side: int) -> int:
    """The most an .npz upload may inflate to: the longest demo the server accepts, with every
    frame at the size the store keeps (a 3000-step demo at 224 px: ~1.35 GB). Larger frames
    are fine in a shorter demo; the store downsizes them anyway."""
    frame = len(schema.CAMERAS) * stored_side * stored_side * 3
    vectors = (schema.STATE_DIM + schema.ACTION_DIM) * np.dtype(np.float64).itemsize
    return max_steps * (frame + vectors)


def _member_header(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[tuple, np.dtype]:
    """Shape and dtype from a member's .npy header: a few bytes inflated, not the array.

    np.load allocates the array a header describes before reading its data, so a
    tiny member claiming shape (10**12,) would raise MemoryError (or eat the RAM).
    """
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
    return shape, dtype


def _placeholder(shape: tuple, dtype: np.dtype) -> np.ndarray:
    """An array of that shape and dtype taking no memory, for validating a header."""
    return np.lib.stride_tricks.as_strided(
        np.zeros(1, dtype=dtype), shape=shape, strides=(0,) * len(shape), writeable=False
    )


def _read_npz(
    body: bytes,
    max_uncompressed: int,
    check: Callable[[dict[str, np.ndarray]], object] | None = None,
) -> dict[str, Any]:
    """The demo's members of an .npz; ``check`` sees placeholders of their declared shapes
    and dtypes first, so that a demo over the limits is refused before anything inflates.
    Other members (a prompt, anything else) are never inflated."""
    try:
        with zipfile.ZipFile(io.BytesIO(body)) as archive:
            arrays = {
                info.filename[: -len(".npy")]: info
                for info in archive.infolist()
                if info.filename.endswith(".npy")
            }
            declared = {key: _member_header(archive, info) for key, info in arrays.items()}
            for key, (_, dtype) in declared.items():  # refuse pickles wherever they are
                if dtype.hasobject:
                    raise DemoError(f"{key} is an object array (a pickle); send plain arrays")
            headers = {key: h for key, h in declared.items() if key in schema.DEMO_KEYS}
            if check is not None:
                check({key: _placeholder(*header) for key, header in headers.items()})
            total = sum(int(np.prod(s, dtype=object)) * d.itemsize for s, d in headers.values())
            if total > max_uncompressed:
                raise DemoError(
                    f"the .npz inflates to {total} bytes; the limit is {max_uncompressed} "
                    "(the step limit at the image size the server stores): send fewer steps "
                    "or smaller frames"
                )
            return {key: _read_member(archive, arrays[key]) for key in headers}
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
        TypeError,  # a header naming a dtype numpy cannot build
    ) as exc:
        # allow_pickle=False makes object arrays fail here, as they should.
        raise DemoError(f"not a readable .npz file (np.savez, no object arrays): {exc}") from exc


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    with archive.open(info) as member:
        return np.lib.format.read_array(member, allow_pickle=False)


def _read_msgpack(body: bytes) -> dict[str, Any]:
    try:
        payload = unpackb(body)
    except WireError as exc:
        raise DemoError(str(exc)) from exc
    if not isinstance(payload, dict):
        raise DemoError("a msgpack demo must be a map of key -> array")
    return payload


def validate_payload(payload: dict[str, Any], max_steps: int, max_image_side: int) -> Demo:
    """A decoded demo (key -> array) checked by the contract, as the store's Demo."""
    limits = contract.DemoLimits(max_steps, max_image_side)
    return Demo.from_checked(contract.validate_demo(payload, limits))


def parse_demo_body(
    body: bytes, content_type: str, max_steps: int, *, stored_side: int, max_image_side: int = 2048
) -> Demo:
    """Decode and validate (CPU-bound: call it off the event loop). ``stored_side``: the
    image size the store keeps, which with ``max_steps`` bounds what an .npz may inflate to.
    Keys other than the demo's (an optional prompt: the task has one) are ignored."""
    kind = content_type.split(";")[0].strip().lower()
    if kind in MSGPACK_TYPES:
        payload = _read_msgpack(body)
    elif kind in NPZ_TYPES or (kind in ("", "application/octet-stream") and body[:2] == b"PK"):
        payload = _read_npz(
            body,
            inflation_cap(max_steps, stored_side),
            lambda declared: validate_payload(declared, max_steps, max_image_side),
        )
    else:
        raise DemoError(
            f"unsupported Content-Type {content_type!r}: send application/msgpack "
            "(openpi encoding) or application/x-npz"
        )
    return validate_payload(payload, max_steps, max_image_side)


# -- storing ----------------------------------------------------------------------------------

IDEMPOTENCY_KEY_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")
IDEMPOTENCY_KEY_PROBLEM = (
    "Idempotency-Key must be 1-128 characters of A-Z, a-z, 0-9, '.', '_', ':', '-'"
)


def uploads_busy_message(retry_after_s: int) -> str:
    return (
        "busy: the server is storing as many demo uploads as it takes at once; "
        f"retry in {retry_after_s} s"
    )


def idempotency_key_problem(key: str | None) -> str | None:
    """What is wrong with an upload's idempotency key, or None (valid, or none sent)."""
    if key is not None and not IDEMPOTENCY_KEY_RE.fullmatch(key):
        return IDEMPOTENCY_KEY_PROBLEM
    return None


@dataclass(frozen=True)
class UploadIdentity:
    task_id: str
    incarnation: str  # the task's when the upload arrived: a re-created task refuses it
    key: str | None  # the idempotency key
    digest: str  # sha256 of what was sent, when a key was sent ("" otherwise)


def store_upload(
    store: RetrievalStore, upload: UploadIdentity, decode: Callable[[], Demo]
) -> StoredDemo:
    """In a worker thread: the demo a retry's key already stored, else ``decode()`` stored.
    Returns once the demo is durable (fsynced and renamed into the task)."""
    if upload.key and (found := store.find_upload(upload.task_id, upload.key, upload.digest)):
        return found
    return store.add_demo(
        upload.task_id,
        decode(),
        incarnation=upload.incarnation,
        idempotency_key=upload.key,
        body_digest=upload.digest,
    )
