"""The protobuf Tensor decoder under hostile input (bad dtypes, shape/bytes mismatches, huge
declared shapes, negative dims): an array of exactly the declared shape or a WireError,
nothing else; and the encodings round trip."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from conftest import fuzz_settings
from hypothesis import given
from hypothesis import strategies as st

from client import protowire, schema, wire
from client.rpc import ricl_pb2 as pb
from client.wire import WireError

INT64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
DTYPE_NAMES = st.one_of(
    st.sampled_from(
        [
            *("uint8", "float32", "<f4", ">f4", "=i8", "bool", "float16", "int64", "<U3", "S4"),
            *("object", "O", "V8", "complex64", "c16", "datetime64[ns]", "", "nonsense", "f4,f4"),
        ]
    ),
    st.text(max_size=12),
)


def decode_or_refuse(tensor: pb.Tensor) -> np.ndarray | None:
    """The decoded array, or None when refused with a WireError (anything else fails)."""
    try:
        array = protowire.from_tensor(tensor)
    except WireError:
        return None
    assert array.shape == tuple(tensor.shape)
    assert array.nbytes == len(tensor.data)
    assert not array.flags.writeable
    return array


@fuzz_settings(300)
@given(
    dtype=DTYPE_NAMES,
    shape=st.lists(st.one_of(st.integers(-3, 6), INT64), max_size=5),
    data=st.binary(max_size=64),
)
def test_any_tensor_decodes_to_its_shape_or_is_refused(
    dtype: str, shape: list[int], data: bytes
) -> None:
    decode_or_refuse(pb.Tensor(dtype=dtype, shape=shape, data=data))


@fuzz_settings(200)
@given(
    dtype=st.sampled_from(["uint8", "float32", "float64", "int16", "bool"]),
    shape=st.lists(st.integers(0, 4), max_size=4),
    extra=st.integers(-3, 3),
)
def test_a_size_mismatch_is_refused(dtype: str, shape: list[int], extra: int) -> None:
    needed = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    tensor = pb.Tensor(dtype=dtype, shape=shape, data=b"\0" * max(0, needed + extra))
    decoded = decode_or_refuse(tensor)
    assert (decoded is not None) == (needed + extra == needed or (needed == 0 and extra < 0))


@pytest.mark.parametrize(
    ("tensor", "message"),
    [
        (pb.Tensor(dtype="object", shape=[1], data=b"\0" * 8), "not allowed"),
        (pb.Tensor(dtype="V8", shape=[1], data=b"\0" * 8), "not allowed"),
        (pb.Tensor(dtype="complex64", shape=[1], data=b"\0" * 8), "not allowed"),
        (pb.Tensor(dtype="no-such-type", shape=[1], data=b"\0"), "unknown array dtype"),
        (pb.Tensor(dtype=">f4", shape=[1], data=b"\0" * 4), "big-endian"),
        (pb.Tensor(dtype="float32", shape=[3], data=b"\0" * 8), "needs 12"),
        (pb.Tensor(dtype="uint8", shape=[-1, 3], data=b"\0" * 3), "non-negative"),
        (pb.Tensor(dtype="uint8", shape=[2**40, 2**40, 3], data=b"\0"), "needs"),
        (pb.Tensor(dtype="uint8", shape=[0, 2**62, 2**62], data=b""), "not one numpy can hold"),
        (pb.Tensor(dtype="uint8", shape=[1] * 65, data=b"\0"), "not one numpy can hold"),
    ],
)
def test_hostile_tensors_are_refused_with_a_reason(tensor: pb.Tensor, message: str) -> None:
    with pytest.raises(WireError, match=message):
        protowire.from_tensor(tensor)


@pytest.mark.parametrize(
    "array",
    [
        np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
        np.linspace(-1, 1, 8, dtype=np.float32),
        np.arange(6, dtype=">i4").reshape(3, 2),  # big-endian in memory, little on the wire
        np.asfortranarray(np.arange(12, dtype=np.float64).reshape(3, 4)),
        np.array([True, False]),
        np.array(["ab", "cde"]),
        np.zeros((0, 3), np.float32),
        np.float32(2.5),
    ],
)
def test_arrays_round_trip(array: np.ndarray) -> None:
    tensor = protowire.to_tensor(array)
    assert tensor.dtype in ("uint8", "float32", "int32", "float64", "bool", "<U3")
    decoded = protowire.from_tensor(pb.Tensor.FromString(tensor.SerializeToString()))
    np.testing.assert_array_equal(decoded, array)
    assert decoded.dtype == np.asarray(array).dtype.newbyteorder("<")


def test_object_arrays_are_never_encoded() -> None:
    with pytest.raises(WireError, match="object"):
        protowire.to_tensor(np.array([{"a": 1}], dtype=object))


def test_an_observation_round_trips_with_its_prompt_under_its_key_sets_name() -> None:
    image = np.zeros((8, 8, 3), np.uint8)
    canonical = {key: image for key in schema.IMAGE_KEYS}
    canonical |= {schema.STATE: np.zeros(8, np.float32), "prompt": "go", "task": "t"}
    decoded = protowire.observation_dict(protowire.to_observation(canonical))
    assert decoded.keys() == canonical.keys() and decoded["prompt"] == "go"
    ricl = {"query_top_image": image, "query_state": np.zeros(8), "query_prompt": "go"}
    decoded = protowire.observation_dict(protowire.to_observation(ricl))
    assert decoded["query_prompt"] == "go" and "prompt" not in decoded
    assert decoded["query_state"].dtype == np.float64


def test_a_reply_round_trips_with_every_policy_field() -> None:
    reply = {
        "actions": np.ones((15, 8), np.float32),
        "task": "t",
        "policy": "ricl",
        "neighbours": [{"demo_id": "demo-000001", "step": 4, "distance": 0.25}],
        "server_timing": {
            "infer_ms": 1.5,
            "queue_ms": 0.1,
            "encode_ms": 0.5,
            "retrieval_ms": 0.2,
            "policy_ms": 0.7,
            "batch_size": 2,
            "prev_total_ms": 3.0,
        },
        "interpolation_weight": 0.5,
        "action_head": "tokens",
        "decode_ok": False,
        "decode_problem": "no end token",
        "action_tokens": 33,
        "neighbours_used": 4,
        "differs_from_neighbour": 0.125,
        "warnings": ["side camera filled"],
    }
    chunk = pb.ActionChunk.FromString(protowire.to_action_chunk(reply).SerializeToString())
    back = protowire.reply_dict(chunk, style="ricl")
    np.testing.assert_array_equal(back.pop("query_actions"), reply["actions"])
    np.testing.assert_array_equal(back.pop("actions"), reply.pop("actions"))
    assert back == reply


@pytest.mark.parametrize("dtype", [",", "f4,", "(2,", "i4" * 40])
def test_dtype_strings_numpy_cannot_parse_are_a_wire_error_over_msgpack_too(dtype: str) -> None:
    """Found by the fuzz test above: np.dtype(",") raises SyntaxError, which the websocket
    answered as an internal error."""
    message = msgpack.packb(
        {b"__ndarray__": True, b"data": b"", b"dtype": dtype, b"shape": [0]}, use_bin_type=True
    )
    with pytest.raises(WireError, match=r"unknown array dtype|is not allowed"):
        wire.unpackb(message)


@pytest.mark.parametrize(
    "obs",
    [
        {"top_image": np.ones((8, 8, 3), np.uint8), "state": [0.5, 1.0], "prompt": "go"},
        {
            "query_top_image": np.ones((4, 4, 3), np.uint8),
            "query_state": np.arange(8, dtype=">f4"),
            "query_prompt": "go",
            "task": "t",
        },
        {
            "observation/exterior_image_1_left": np.ones((6, 6, 3), np.uint8)[:, ::2],
            "observation/joint_position": np.arange(7, dtype=np.float64),
            "prompt": "go",
        },
    ],
)
def test_the_dict_encoded_alongside_is_what_decoding_the_message_gives(obs: dict) -> None:
    message, as_written = protowire.encoded_observation(obs)
    assert_same_observation(as_written, protowire.observation_dict(message))


def assert_same_observation(got: dict, expected: dict) -> None:
    """The same keys, strings equal, arrays equal in dtype, shape and values."""
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, str):
            assert got[key] == value
        else:
            assert got[key].dtype == value.dtype and got[key].shape == value.shape
            np.testing.assert_array_equal(got[key], value)


SERIALISED_CASES = [
    {"top_image": np.ones((8, 8, 3), np.uint8), "state": [0.5, 1.0], "prompt": "go"},
    {  # RICL's keys, a big-endian state, its own task
        "query_top_image": np.arange(48, dtype=np.uint8).reshape(4, 4, 3),
        "query_state": np.arange(8, dtype=">f4"),
        "query_prompt": "go",
        "task": "t",
    },
    {  # openpi's DROID keys, a non-contiguous image, no task (the policy's default fills it)
        "observation/exterior_image_1_left": np.ones((6, 6, 3), np.uint8)[:, ::2],
        "observation/joint_position": np.arange(7, dtype=np.float64),
        "prompt": "ünïcode prompt",
    },
    {  # a scalar, an empty array, a 200-dim shape varint, an empty task naming none
        "scalar": np.float32(3.5),
        "empty": np.zeros((0, 3), np.int64),
        "long": np.zeros(300, np.int16),
        "task": "",
        "skipped": None,
    },
]


@pytest.mark.parametrize("obs", SERIALISED_CASES)
@pytest.mark.parametrize("default_task", ["", "default-task"])
def test_an_observation_serialised_directly_is_the_message_protobuf_builds(
    obs: dict, default_task: str
) -> None:
    message, as_written = protowire.encoded_observation(obs)
    if default_task and not message.task:
        message.task = as_written[schema.TASK] = default_task
    data, written = protowire.serialized_observation(obs, default_task=default_task)
    assert pb.Observation.FromString(data) == message  # maps compare regardless of order
    assert len(data) == len(message.SerializeToString())
    assert_same_observation(written, as_written)


@given(
    st.dictionaries(
        st.text(min_size=1, max_size=12),
        st.tuples(
            st.sampled_from(["u1", "<f4", ">f8", "<i8", ">u2", "?"]),
            st.lists(st.integers(0, 300), max_size=3),
        ),
        max_size=4,
    ),
    st.text(max_size=20),
)
@fuzz_settings(max_examples=60)
def test_serialising_directly_agrees_with_protobuf_on_any_arrays(
    shapes: dict[str, tuple[str, list[int]]], prompt: str
) -> None:
    rng = np.random.default_rng(0)
    obs: dict = {}
    for key, (dtype, shape) in shapes.items():
        if np.prod(shape) > 2000:
            shape = shape[:1]
        obs[key] = rng.integers(0, 2, shape).astype(dtype)
    if prompt:
        obs["prompt"] = prompt
    data, _ = protowire.serialized_observation(obs)
    assert pb.Observation.FromString(data) == protowire.encoded_observation(obs)[0]


def test_serialising_directly_refuses_what_protobuf_encoding_refuses() -> None:
    with pytest.raises(WireError, match="object"):
        protowire.serialized_observation({"state": np.array([object()])})
