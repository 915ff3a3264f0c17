"""The protobuf encoding of ricl.v1 (proto/ricl/v1/ricl.proto): arrays as ``Tensor``, an
observation dict as ``Observation``, a reply as ``ActionChunk``, and back.

The gRPC twin of ``client.wire``: one definition for the robot (client.grpc_policy) and the
server (server.rpc). A Tensor is raw C-order little-endian bytes with a numpy dtype name;
its shape and size get ``client.wire``'s checks, so a malformed one raises the same
``WireError`` as a malformed msgpack array. Nothing here ever unpickles.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
from google.protobuf import json_format
from google.protobuf.message import DecodeError

from client import schema
from client.contract import OBSERVATION_MARKERS, OBSERVATION_PROMPT_KEYS, RICL_STYLE
from client.rpc import ricl_pb2 as pb
from client.wire import WireError, array_from_bytes, parse_dtype

PROMPT_KEYS = frozenset(OBSERVATION_PROMPT_KEYS.values())
# What a policy may add to a reply, each an optional field of ActionChunk.
POLICY_FIELDS = (
    "interpolation_weight",
    "action_head",
    "decode_ok",
    "decode_problem",
    "action_tokens",
    "neighbours_used",
    "differs_from_neighbour",
    "context_gate",
)
STRUCT = "google.protobuf.Struct"
TIMING_FIELDS = ("infer_ms", "queue_ms", "encode_ms", "retrieval_ms", "policy_ms", "batch_size")


# -- arrays -----------------------------------------------------------------------------------


@functools.cache
def _dtype_name(dtype: np.dtype) -> str:
    """numpy's name ('float32') where it names the dtype alone, else its string ('<U5')."""
    try:
        return dtype.name if np.dtype(dtype.name) == dtype else dtype.str
    except TypeError:  # 'str96' names no dtype
        return dtype.str


def to_tensor(value: Any) -> pb.Tensor:
    tensor = pb.Tensor()
    fill_tensor(tensor, value)
    return tensor


def _little_endian(value: Any) -> np.ndarray:
    """``value`` as the C-order little-endian array a Tensor carries."""
    array = np.asarray(value)
    if array.dtype.kind in "VOc":
        raise WireError(f"cannot send arrays of dtype {array.dtype} (object/void/complex)")
    return np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))


def fill_tensor(tensor: pb.Tensor, value: Any) -> np.ndarray:
    """Write ``value`` into ``tensor`` in place (a message's field: no copy of a copy);
    returns the array written, equal to what ``from_tensor`` will read back."""
    little = _little_endian(value)
    tensor.dtype = _dtype_name(little.dtype)
    tensor.shape[:] = little.shape
    tensor.data = little.tobytes(order="C")
    return little


def from_tensor(tensor: pb.Tensor) -> np.ndarray:
    """A read-only array over the Tensor's bytes; WireError naming what is wrong."""
    dtype = parse_dtype(tensor.dtype)
    if dtype.byteorder == ">":
        raise WireError(
            f"Tensor dtype {tensor.dtype!r} is big-endian; Tensor data is little-endian: "
            f"send {dtype.newbyteorder('<').name!r}"
        )
    return array_from_bytes(dtype.newbyteorder("<"), list(tensor.shape), tensor.data)


def arrays_from(tensors: Mapping[str, pb.Tensor]) -> dict[str, np.ndarray]:
    return {key: _named(key, tensor) for key, tensor in tensors.items()}


def _named(key: str, tensor: pb.Tensor) -> np.ndarray:
    try:
        return from_tensor(tensor)
    except WireError as exc:
        raise WireError(f"{key}: {exc}") from exc


# -- observations ---------------------------------------------------------------------------


def to_observation(obs: Mapping[str, Any]) -> pb.Observation:
    """An observation dict (any key set the websocket takes) as an Observation message."""
    return encoded_observation(obs)[0]


def _observation_fields(obs: Mapping[str, Any]) -> tuple[str, str, dict[str, Any]]:
    """An observation dict's prompt, task and arrays (as given), the way Observation holds
    them: a string under a prompt key is the prompt, under ``task`` the task; None is left out."""
    prompt, task, arrays = "", "", {}
    for key, value in obs.items():
        if value is None:
            continue
        if isinstance(value, str) and key in PROMPT_KEYS:
            prompt = value
        elif isinstance(value, str) and key == schema.TASK:
            task = value
        else:
            arrays[key] = value
    return prompt, task, arrays


def encoded_observation(obs: Mapping[str, Any]) -> tuple[pb.Observation, dict[str, Any]]:
    """The Observation message and ``observation_dict`` of it, the latter from the arrays
    as written rather than decoded again (a robot checks what it sends, every step)."""
    prompt, task, values = _observation_fields(obs)
    message = pb.Observation(prompt=prompt, task=task)
    arrays = {key: fill_tensor(message.arrays[key], value) for key, value in values.items()}
    return message, _with_prompt_and_task(arrays, prompt, task)


def serialized_observation(
    obs: Mapping[str, Any], default_task: str = ""
) -> tuple[bytes, dict[str, Any]]:
    """``encoded_observation``'s message already serialised (``default_task`` where the
    observation names none), written straight into the wire format: each array's bytes
    are copied once, into the message, where building an Observation and serialising it
    copies them three times. A DROID-sized observation (three 224x224 images) measured
    ~0.2 ms this way against ~1 ms through the protobuf runtime (and ~0.9 ms for
    msgpack): most of it is allocating and touching fresh buffers of that size."""
    prompt, task, values = _observation_fields(obs)
    task = task or default_task  # an empty task names none
    parts: list[bytes | memoryview] = []
    arrays = {key: _little_endian(value) for key, value in values.items()}
    for key, array in arrays.items():
        _map_entry(parts, key, array)
    for number, text in ((2, prompt), (3, task)):
        _string_field(parts, number, text)
    return b"".join(parts), _with_prompt_and_task(arrays, prompt, task)


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _delimited(number: int, length: int) -> bytes:
    """The tag and length of a length-delimited field (every field here numbers < 16)."""
    return bytes((number << 3 | 2,)) + _varint(length)


def _string_field(parts: list, number: int, text: str) -> None:
    if text:  # proto3 leaves empty strings out
        data = text.encode()
        parts += [_delimited(number, len(data)), data]


def _tensor_parts(array: np.ndarray) -> list[bytes | memoryview]:
    """Tensor {dtype = 1; repeated int64 shape = 2 (packed); bytes data = 3}."""
    parts: list[bytes | memoryview] = []
    _string_field(parts, 1, _dtype_name(array.dtype))
    if array.ndim:
        packed = b"".join(_varint(n) for n in array.shape)
        parts += [_delimited(2, len(packed)), packed]
    if array.nbytes:
        parts += [_delimited(3, array.nbytes), memoryview(array.reshape(-1).view(np.uint8))]
    return parts


def _map_entry(parts: list, key: str, array: np.ndarray) -> None:
    """One ``arrays`` entry of Observation (field 1): {string key = 1; Tensor value = 2}."""
    tensor = _tensor_parts(array)
    tensor_size = sum(len(p) for p in tensor)
    entry: list[bytes | memoryview] = []
    _string_field(entry, 1, key)
    entry.append(_delimited(2, tensor_size))
    entry_size = sum(len(p) for p in entry) + tensor_size
    parts += [_delimited(1, entry_size), *entry, *tensor]


def observation_dict(message: pb.Observation) -> dict[str, Any]:
    """What the websocket would have decoded from the same observation: arrays by key, the
    prompt under the key its key set reads (``prompt``, or ``query_prompt`` for RICL's)."""
    return _with_prompt_and_task(arrays_from(message.arrays), message.prompt, message.task)


def parsed_observation(raw: bytes) -> dict[str, Any]:
    """``observation_dict`` of the serialised Observation ``raw``; bytes that are none get
    a WireError (the client's mistake, INVALID_ARGUMENT), not the runtime's DecodeError.
    (Reading the arrays in place with a wire-format reader of our own was tried: no faster
    end to end, docs/benchmarks/bench_transports.txt.)"""
    try:
        message = pb.Observation.FromString(raw)
    except DecodeError as exc:
        raise WireError(f"not a serialised ricl.v1.Observation: {exc}") from exc
    return observation_dict(message)


def _with_prompt_and_task(obs: dict[str, Any], prompt: str, task: str) -> dict[str, Any]:
    if prompt:
        obs[_prompt_key(obs)] = prompt
    if task:
        obs[schema.TASK] = task
    return obs


def _prompt_key(obs: Mapping[str, Any]) -> str:
    for style, marker in OBSERVATION_MARKERS.items():
        if marker in obs:
            return OBSERVATION_PROMPT_KEYS[style]
    return schema.PROMPT


# -- replies --------------------------------------------------------------------------------


def to_action_chunk(reply: Mapping[str, Any]) -> pb.ActionChunk:
    """The server's reply dict (InferenceEngine) as an ActionChunk."""
    timing = reply.get("server_timing", {})
    chunk = pb.ActionChunk(
        task=reply.get("task", ""),
        policy=reply.get("policy", ""),
        neighbours=[pb.Neighbour(**n) for n in reply.get("neighbours", [])],
        server_timing=pb.ServerTiming(**{k: timing[k] for k in TIMING_FIELDS if k in timing}),
        warnings=list(reply.get("warnings", [])),
    )
    fill_tensor(chunk.actions, np.asarray(reply["actions"], dtype=np.float32))
    if timing.get("prev_total_ms") is not None:
        chunk.server_timing.prev_total_ms = timing["prev_total_ms"]
    for name in POLICY_FIELDS:
        if reply.get(name) is not None:
            setattr(chunk, name, reply[name])
    return chunk


def reply_dict(chunk: pb.ActionChunk, style: str | None = None) -> dict[str, Any]:
    """An ActionChunk as the websocket's reply: ``actions``, ``server_timing`` and the
    neighbours as lists; ``query_actions`` too for an observation in RICL's keys."""
    timing: dict[str, float] = {k: getattr(chunk.server_timing, k) for k in TIMING_FIELDS}
    if chunk.server_timing.HasField("prev_total_ms"):
        timing["prev_total_ms"] = chunk.server_timing.prev_total_ms
    actions = from_tensor(chunk.actions)
    reply: dict[str, Any] = {
        "actions": actions,
        "task": chunk.task,
        "policy": chunk.policy,
        "neighbours": [
            {"demo_id": n.demo_id, "step": n.step, "distance": n.distance} for n in chunk.neighbours
        ],
        "server_timing": timing,
    }
    reply.update({name: getattr(chunk, name) for name in POLICY_FIELDS if chunk.HasField(name)})
    if style == RICL_STYLE:
        reply["query_actions"] = actions
    if chunk.warnings:
        reply["warnings"] = list(chunk.warnings)
    return reply


def message_dict(message: Any) -> dict[str, Any]:
    """A message's set fields as plain Python values, integers as ints (json_format's
    MessageToDict writes 64-bit integers as strings); for Task, ServerInfo and the like
    (no map fields)."""
    out: dict[str, Any] = {}
    for field in message.DESCRIPTOR.fields:
        if field.has_presence and not message.HasField(field.name):
            continue
        value = getattr(message, field.name)
        if field.message_type is not None and field.message_type.full_name == STRUCT:
            value = json_format.MessageToDict(value)
        elif field.message_type is not None:
            value = [message_dict(v) for v in value] if field.is_repeated else message_dict(value)
        elif field.is_repeated:
            value = list(value)
        out[field.name] = value
    return out


def demo_steps(demo: Mapping[str, Any], start: int, stop: int) -> pb.DemoUpload:
    """Steps ``start:stop`` of a demo's keys as one DemoUpload message."""
    steps = pb.DemoSteps()
    for key in schema.DEMO_KEYS:
        fill_tensor(steps.arrays[key], np.asarray(demo[key])[start:stop])
    return pb.DemoUpload(steps=steps)
