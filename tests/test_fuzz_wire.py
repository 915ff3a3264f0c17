"""Property-based fuzzing of the openpi msgpack-numpy codec (client/wire.py).

Whatever bytes arrive, `unpackb` returns a value or raises `WireError`; it never
raises anything else, never unpickles, and never allocates much more memory than
the message it was given (decoded arrays are views of the message bytes).
"""

from __future__ import annotations

import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest
from conftest import fuzz_settings
from hypothesis import given
from hypothesis import strategies as st

from client.wire import WireError, packb, unpackb

FAST = fuzz_settings(150)
LONG = fuzz_settings(3000)

# dtype strings a hostile or buggy sender might put in an ndarray map.
DTYPES = [
    "<f4",
    "<f8",
    ">f8",
    "<f2",
    "|u1",
    "|i1",
    "<i8",
    ">u8",
    "|b1",
    "?",
    "<U4",
    "<U0",
    "|S3",
    "|S0",
    "S",
    "U",
    "<M8[s]",
    "<m8[ns]",
    "M8",
    "|O",
    "O",
    "object",
    "|V8",
    "V",
    "<c8",
    "<c16",
    "(2,)i4",
    "(2,3)f4",
    "i4,i4",
    "[('a', '<f4')]",
    "f4\x00",
    "",
    "nonsense",
    "<f4 ",
    "float32",
    "int",
    "str",
    "bytes",
    "S99999999999999999999",
    "U2147483647",
]
HUGE_INTS = st.sampled_from([2**31, 2**32, 2**62, 2**63 - 1, 2**64 - 1, -1, -(2**63)])
DIMS = st.one_of(st.integers(0, 6), HUGE_INTS, st.integers(-(2**63), 2**64 - 1))
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=64),
)


def ndarray_maps() -> st.SearchStrategy[dict]:
    """Tagged ndarray maps: mostly well-formed-looking, with every field possibly wrong."""
    dtype = st.one_of(
        st.sampled_from(DTYPES),
        st.sampled_from(DTYPES).map(str.encode),
        st.text(max_size=8),
        SCALARS,
    )
    shape = st.one_of(
        st.lists(DIMS, max_size=5),
        st.lists(DIMS, max_size=3).map(tuple),
        SCALARS,
        st.lists(SCALARS, max_size=3),
    )
    data = st.one_of(st.binary(max_size=256), SCALARS, st.lists(st.integers(0, 255), max_size=4))
    marker = st.sampled_from([True, False, 1, None, b"x"])
    return st.fixed_dictionaries(
        {b"__ndarray__": marker},
        optional={b"dtype": dtype, b"shape": shape, b"data": data},
    )


def npgeneric_maps() -> st.SearchStrategy[dict]:
    return st.fixed_dictionaries(
        {b"__npgeneric__": st.sampled_from([True, False, 0])},
        optional={
            b"dtype": st.one_of(st.sampled_from(DTYPES), SCALARS),
            b"data": st.one_of(SCALARS, st.lists(SCALARS, max_size=3)),
        },
    )


def structures(max_leaves: int = 20) -> st.SearchStrategy[Any]:
    leaves = st.one_of(SCALARS, ndarray_maps(), npgeneric_maps())
    keys = st.one_of(st.text(max_size=12), st.binary(max_size=12), st.integers(-5, 5))
    return st.recursive(
        leaves,
        lambda children: st.one_of(
            st.lists(children, max_size=4), st.dictionaries(keys, children, max_size=4)
        ),
        max_leaves=max_leaves,
    )


def _leaves(value: Any) -> list[Any]:
    """Every leaf of a decoded message, iteratively (messages may nest ~1000 deep)."""
    leaves, stack = [], [value]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list | tuple):
            stack.extend(item)
        else:
            leaves.append(item)
    return leaves


def array_bytes(value: Any) -> int:
    """Total nbytes of every ndarray/numpy scalar reachable in a decoded message."""
    return sum(int(x.nbytes) for x in _leaves(value) if isinstance(x, np.ndarray | np.generic))


def decode_or_wire_error(data: bytes) -> Any:
    """The property itself: a value, or WireError; no other exception, bounded memory."""
    tracemalloc.start()
    try:
        result = unpackb(data)
    except WireError as exc:
        assert str(exc), "a WireError must say what is wrong"
        return None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    # Decoding may build Python objects for the message's contents, never buffers sized
    # by what a header claims: bounded by a small multiple of the input.
    assert peak < 64 * len(data) + 2**20, (peak, len(data))
    assert array_bytes(result) <= len(data) + 1024
    for array in (x for x in _leaves(result) if isinstance(x, np.ndarray)):
        assert array.dtype.kind not in "OVc" and not array.dtype.hasobject
    return result


@FAST
@given(st.binary(max_size=512))
def test_arbitrary_bytes(data: bytes) -> None:
    decode_or_wire_error(data)


@FAST
@given(structures())
def test_arbitrary_msgpack_structures(obj: Any) -> None:
    decode_or_wire_error(msgpack.packb(obj, use_bin_type=True))


@FAST
@given(ndarray_maps())
def test_malicious_ndarray_maps(obj: dict) -> None:
    result = decode_or_wire_error(msgpack.packb(obj, use_bin_type=True))
    if isinstance(result, np.ndarray):
        # Accepted: then it is exactly what the map described, no more.
        assert list(result.shape) == list(obj[b"shape"])
        assert result.nbytes == len(obj[b"data"])
        assert not result.flags.writeable


@FAST
@given(structures(), st.data())
def test_mutated_valid_messages(obj: Any, data: st.DataObject) -> None:
    """Flip, drop and insert bytes in a well-formed message."""
    message = bytearray(packb({"observation/state": np.zeros(8, np.float32), "prompt": "p"}))
    message += msgpack.packb(obj, use_bin_type=True)
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, max(len(message) - 1, 0)))
        op = data.draw(st.sampled_from(["flip", "drop", "insert", "truncate"]))
        if op == "flip" and message:
            message[pos] ^= data.draw(st.integers(1, 255))
        elif op == "drop" and message:
            del message[pos]
        elif op == "insert":
            message.insert(pos, data.draw(st.integers(0, 255)))
        else:
            del message[pos:]
    decode_or_wire_error(bytes(message))


@pytest.mark.parametrize("depth", [10, 500, 5000, 100_000])
def test_deep_nesting_is_refused_or_decoded(depth: int) -> None:
    decode_or_wire_error(b"\x91" * depth + b"\xc0")  # [[[...[nil]...]]]
    decode_or_wire_error(b"\x81\xa1k" * depth + b"\xc0")  # {"k": {"k": ... nil}}


@pytest.mark.parametrize(
    "shape",
    [[2**64 - 1], [2**63 - 1, 2], [2**32, 2**32], [2**62 + 1, 4], [0, 2**63 - 1], [-1], [True]],
)
def test_huge_or_overflowing_shapes_never_allocate(shape: list[int]) -> None:
    for data in (b"", b"\x00" * 4, b"\x00" * 16):
        message = msgpack.packb(
            {b"__ndarray__": True, b"data": data, b"dtype": "|u1", b"shape": shape}
        )
        result = decode_or_wire_error(message)
        if isinstance(result, np.ndarray):
            assert result.nbytes == len(data)


@pytest.mark.parametrize("dtype", ["|O", "O", "object", "|V8", "<c8", "i4,i4", "(2,)i4"])
def test_refused_dtypes_name_the_problem(dtype: str) -> None:
    message = msgpack.packb(
        {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": dtype, b"shape": [1]}
    )
    with pytest.raises(WireError, match="not allowed"):
        unpackb(message)
    with pytest.raises(WireError):
        unpackb(msgpack.packb({b"__npgeneric__": True, b"data": 0, b"dtype": dtype}))


@given(
    st.dictionaries(
        st.text(max_size=10),
        st.one_of(
            SCALARS,
            st.sampled_from(["<f4", "|u1", "<i8", "?", "<U3"]).flatmap(
                lambda dt: st.lists(st.integers(0, 3), max_size=3).map(
                    lambda shape, dt=dt: np.zeros(shape, dtype=dt)
                )
            ),
        ),
        max_size=5,
    )
)
@FAST
def test_round_trip_of_valid_messages(obj: dict[str, Any]) -> None:
    decoded = unpackb(packb(obj))
    assert set(decoded) == set(obj)
    for key, value in obj.items():
        if isinstance(value, np.ndarray):
            assert decoded[key].dtype == value.dtype and decoded[key].shape == value.shape
            np.testing.assert_array_equal(decoded[key], value)


@pytest.mark.slow
@LONG
@given(st.one_of(st.binary(max_size=4096), structures(60).map(msgpack.packb)))
def test_long_fuzz(data: bytes) -> None:
    decode_or_wire_error(data)
