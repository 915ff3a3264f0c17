"""The openpi wire encoding: msgpack with numpy arrays as tagged maps.

An ndarray travels as ``{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4",
b"shape": [...]}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": item,
b"dtype": ...}``. Object, void and complex dtypes are refused in both directions:
nothing here ever unpickles. This module is the one definition of the encoding;
the server imports it too.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = frozenset("VOc")
# What `data` of a numpy scalar may be, by dtype kind (what `.item()` gives when packing).
_SCALAR_DATA: dict[str, tuple[type, ...]] = {
    "b": (bool,),
    "i": (int,),
    "u": (int,),
    "f": (float, int),
    "U": (str,),
    "S": (bytes,),
    "M": (int,),
    "m": (int,),
}


class WireError(ValueError):
    """A message that is not valid openpi msgpack (the sender's fault)."""


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise WireError(f"cannot send arrays of dtype {obj.dtype} (object/void/complex)")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise WireError(f"cannot send scalars of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack-encode {type(obj).__name__}")


def parse_dtype(raw: Any) -> np.dtype:
    """A dtype from its name ('<f4', 'float32'); object, void and complex ones refused."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str):
        raise WireError("array 'dtype' must be a string such as '<f4'")
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError, SyntaxError) as exc:  # "," reaches a SyntaxError
        raise WireError(f"unknown array dtype {raw[:40]!r}") from exc
    if dtype.kind in _REFUSED_KINDS or dtype.hasobject:
        raise WireError(f"array dtype {raw!r} is not allowed (object/void/complex)")
    return dtype


def array_from_bytes(dtype: np.dtype, shape: Any, data: Any) -> np.ndarray:
    """A read-only view of ``data`` as an array, once its shape and size are checked (the
    one check of an encoded array: msgpack here, the protobuf Tensor in client.protowire)."""
    if not isinstance(shape, list | tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise WireError("array 'shape' must be a list of non-negative integers")
    if not isinstance(data, bytes):
        raise WireError("array 'data' must be raw bytes")
    expected = math.prod(shape) * dtype.itemsize  # Python ints: no overflow for huge shapes
    if len(data) != expected:
        raise WireError(
            f"array data is {len(data)} bytes but shape {list(shape)} of {dtype.str} "
            f"needs {expected}"
        )
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except (ValueError, OverflowError) as exc:  # over numpy's 64 dims, or sides past intp
        raise WireError(f"array shape {list(shape)} is not one numpy can hold: {exc}") from exc


def _decode_ndarray(obj: dict) -> np.ndarray:
    return array_from_bytes(parse_dtype(obj.get(b"dtype")), obj.get(b"shape"), obj.get(b"data"))


def _decode_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return _decode_ndarray(obj)
    if b"__npgeneric__" in obj:
        dtype = parse_dtype(obj.get(b"dtype"))
        data = obj.get(b"data")
        if not isinstance(data, _SCALAR_DATA.get(dtype.kind, ())):
            raise WireError(f"numpy scalar of dtype {dtype.str} cannot hold {type(data).__name__}")
        try:
            return dtype.type(data)
        except (TypeError, ValueError, OverflowError) as exc:
            raise WireError(f"bad numpy scalar of dtype {dtype.str}") from exc
    return obj


def packb(obj: Any) -> bytes:
    """Encode a (nested) dict of arrays, scalars, strings and lists."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(data: bytes, *, max_bytes: int | None = None) -> Any:
    """Decode a message; raise WireError naming the problem when it is malformed.

    Decoded arrays are read-only views of ``data``: copy before writing.
    """
    if max_bytes is not None and len(data) > max_bytes:
        raise WireError(f"message is {len(data)} bytes; the limit is {max_bytes}")
    try:
        return msgpack.unpackb(data, object_hook=_decode_hook, raw=False, strict_map_key=False)
    except WireError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError, KeyError) as exc:
        raise WireError(f"not a valid msgpack message: {exc}") from exc
