"""The openpi msgpack-numpy encoding: round trips and refusals."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from client.wire import WireError, packb, unpackb


def test_arrays_and_scalars_round_trip() -> None:
    message = {
        "a": np.arange(6, dtype="<f4").reshape(2, 3),
        "s": np.int64(3),
        "f": np.float32(1.5),
        "b": np.bool_(True),
        "nested": [{"x": np.uint8(7)}],
    }
    decoded = unpackb(packb(message))
    np.testing.assert_array_equal(decoded["a"], message["a"])
    assert decoded["a"].dtype == np.float32 and not decoded["a"].flags.writeable
    for key in ("s", "f", "b"):
        assert decoded[key] == message[key] and decoded[key].dtype == message[key].dtype
    assert decoded["nested"][0]["x"].dtype == np.uint8


@pytest.mark.parametrize("data, dtype", [(None, "<f8"), ({}, "<U1"), ("x", "<i8"), (1.5, "<i4")])
def test_scalars_whose_data_does_not_fit_their_dtype_are_refused(data, dtype) -> None:
    with pytest.raises(WireError, match="cannot hold"):
        unpackb(msgpack.packb({b"__npgeneric__": True, b"data": data, b"dtype": dtype}))


def test_object_arrays_are_refused_both_ways() -> None:
    with pytest.raises(WireError):
        packb({"x": np.array([{}], dtype=object)})
    with pytest.raises(WireError, match="not allowed"):
        unpackb(msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}))
