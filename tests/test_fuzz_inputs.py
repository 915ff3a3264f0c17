"""Property-based fuzzing of what the server builds from decoded messages.

`parse_observation` gives an ObservationError or a valid Observation; demo parsing
(`parse_demo_body`, `validate_demo`) gives a DemoError or a valid Demo. Nothing else
escapes: any other exception would be a 500 for what is the client's fault.
"""

from __future__ import annotations

import io
import zipfile
from typing import Any

import numpy as np
import pytest
from conftest import fuzz_settings, make_demo
from hypothesis import given
from hypothesis import strategies as st

from client import schema
from client.schema import MAX_ABS_VALUE
from client.wire import packb
from retrieval_store.demo import Demo, DemoError, validate_demo
from server.adapters import (
    CANONICAL_STYLE,
    DROID_STYLE,
    RICL_STYLE,
    Observation,
    ObservationError,
    parse_observation,
)
from server.demo_upload import _read_npz, parse_demo_body

FAST = fuzz_settings(120)
LONG = fuzz_settings(2000)
MAX_SIDE = 40  # a small image limit, so generated images straddle it
MAX_STEPS = 6
STORED_SIDE = 32  # the image size a store keeps: with MAX_STEPS, what an .npz may inflate to

OBS_KEYS = [
    *schema.IMAGE_KEYS,
    schema.STATE,
    schema.PROMPT,
    schema.TASK,
    "observation/exterior_image_1_left",
    "observation/exterior_image_2_left",
    "observation/wrist_image_left",
    "observation/joint_position",
    "observation/gripper_position",
    "query_top_image",
    "query_right_image",
    "query_wrist_image",
    "query_state",
    "query_prompt",
]
DTYPES = ["|u1", "<f4", "<f8", "<i8", "|b1", "<U3", "|S2", "<M8[s]", "<f2", "<u2", "|i1"]


def arrays(max_dims: int = 4, max_side: int = MAX_SIDE + 4) -> st.SearchStrategy[np.ndarray]:
    sides = st.sampled_from([0, 1, 3, 7, 8, 9, max_side - 4, max_side - 3])
    shape = st.lists(sides, max_size=max_dims).map(tuple)
    dtype = st.sampled_from(DTYPES)

    def build(dt: str, shp: tuple[int, ...], fill: float) -> np.ndarray:
        if dt.startswith(("<U", "|S")):
            return np.full(shp, "1", dtype=dt)
        if dt.startswith("<M8"):
            return np.zeros(shp, dtype=dt)
        with np.errstate(all="ignore"):
            return np.full(shp, fill).astype(dt)

    fills = st.sampled_from([0.0, 1.0, 255.0, -1.0, 1e39, float("nan"), float("inf"), 2e3])
    return st.builds(build, dtype, shape, fills)


def image_like() -> st.SearchStrategy[np.ndarray]:
    """Images that are right, or wrong in exactly one way."""
    side = st.sampled_from([7, 8, 9, 23, MAX_SIDE, MAX_SIDE + 1])
    channels = st.sampled_from([3, 3, 3, 1, 4])
    dtype = st.sampled_from([np.uint8, np.uint8, np.uint8, np.float32, np.int16])
    return st.builds(lambda h, w, c, dt: np.zeros((h, w, c), dtype=dt), side, side, channels, dtype)


VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(),
    st.text(max_size=10),
    st.binary(max_size=10),
    arrays(),
    image_like(),
    # nested and ragged lists, which numpy refuses to turn into arrays
    st.lists(st.one_of(st.floats(), st.integers(-(2**70), 2**70), st.text(max_size=2)), max_size=9),
    st.lists(st.lists(st.integers(0, 3), max_size=3), max_size=3),
    st.lists(st.one_of(st.integers(), st.lists(st.integers(), max_size=2)), max_size=8),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def observations() -> st.SearchStrategy[dict[Any, Any]]:
    known = st.dictionaries(st.sampled_from(OBS_KEYS), VALUES, max_size=len(OBS_KEYS))
    other = st.dictionaries(st.one_of(st.text(max_size=5), st.integers()), VALUES, max_size=2)
    return st.builds(lambda a, b: {**b, **a}, known, other)


def good_image() -> np.ndarray:
    return np.zeros((16, 16, 3), np.uint8)


def near_valid_observations() -> st.SearchStrategy[dict[str, Any]]:
    """A valid observation of one style with one key replaced or removed."""
    styles = {
        CANONICAL_STYLE: {
            **{k: good_image() for k in schema.IMAGE_KEYS},
            schema.STATE: np.zeros(8, np.float32),
        },
        DROID_STYLE: {
            "observation/exterior_image_1_left": good_image(),
            "observation/wrist_image_left": good_image(),
            "observation/joint_position": np.zeros(7),
            "observation/gripper_position": np.zeros(1),
        },
        RICL_STYLE: {
            "query_top_image": good_image(),
            "query_right_image": good_image(),
            "query_wrist_image": good_image(),
            "query_state": [0.0] * 8,
        },
    }

    def mutate(style: str, key_index: int, value: Any, drop: bool) -> dict[str, Any]:
        obs = dict(styles[style])
        key = sorted(obs)[key_index % len(obs)]
        if drop:
            del obs[key]
        else:
            obs[key] = value
        return obs

    return st.builds(
        mutate, st.sampled_from(sorted(styles)), st.integers(0, 10), VALUES, st.booleans()
    )


def check_observation(obs: Any) -> None:
    try:
        parsed = parse_observation(obs, max_image_side=MAX_SIDE)
    except ObservationError as exc:
        assert str(exc)
        return
    assert isinstance(parsed, Observation)
    assert parsed.style in (CANONICAL_STYLE, DROID_STYLE, RICL_STYLE)
    for image in parsed.images():
        assert isinstance(image, np.ndarray) and image.dtype == np.uint8
        assert image.ndim == 3 and image.shape[2] == 3
        assert min(image.shape[:2]) >= 8 and max(image.shape[:2]) <= MAX_SIDE
    assert parsed.state.shape == (8,) and parsed.state.dtype == np.float32
    assert np.isfinite(parsed.state).all()
    assert parsed.prompt is None or isinstance(parsed.prompt, str)
    assert parsed.task is None or isinstance(parsed.task, str)


@FAST
@given(observations())
def test_parse_observation_arbitrary_dicts(obs: dict) -> None:
    check_observation(obs)


@FAST
@given(near_valid_observations())
def test_parse_observation_one_key_wrong(obs: dict) -> None:
    check_observation(obs)


@FAST
@given(st.one_of(VALUES, st.lists(VALUES, max_size=3)))
def test_parse_observation_non_dicts(obs: Any) -> None:
    check_observation(obs)


@pytest.mark.parametrize(
    "state", [[1, [2, 3]], [[1.0] * 8, [1.0]], [[0.0] * 8, 0.0], [np.zeros(3), 1.0]]
)
def test_ragged_state_lists_are_observation_errors(state: list) -> None:
    obs = {**{k: good_image() for k in schema.IMAGE_KEYS}, schema.STATE: state}
    with pytest.raises(ObservationError, match="observation/state"):
        parse_observation(obs)


# ---- demos -------------------------------------------------------------------------------


def check_demo(demo: Demo, max_steps: int = MAX_STEPS) -> None:
    assert isinstance(demo, Demo)
    steps = demo.length
    assert 1 <= steps <= max_steps
    for camera in ("top", "side", "wrist"):
        frames = demo.images(camera)
        assert frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[-1] == 3
        assert frames.shape[0] == steps and min(frames.shape[1:3]) >= 8
    for values in (demo.state, demo.actions):
        assert values.shape == (steps, 8) and values.dtype == np.float32
        assert np.isfinite(values).all() and np.abs(values).max(initial=0) <= MAX_ABS_VALUE


def demo_payloads() -> st.SearchStrategy[dict[str, Any]]:
    """A valid small demo with some keys replaced, removed, or sliced to other lengths."""
    base = make_demo(steps=4, size=8, seed=3)
    demo_keys = [*schema.DEMO_KEYS, schema.PROMPT]

    def mutate(changes: list[tuple[int, str, Any]]) -> dict[str, Any]:
        payload: dict[str, Any] = dict(base)
        for index, how, value in changes:
            key = demo_keys[index % len(demo_keys)]
            if how == "drop":
                payload.pop(key, None)
            elif how == "slice" and _has_time_axis(payload.get(key)):
                payload[key] = payload[key][: index % 6]
            elif how == "repeat" and _has_time_axis(payload.get(key)):
                payload[key] = np.concatenate([payload[key]] * 3)
            else:
                payload[key] = value
        return payload

    change = st.tuples(
        st.integers(0, 11), st.sampled_from(["drop", "slice", "repeat", "set"]), VALUES
    )
    return st.lists(change, max_size=3).map(mutate)


def _has_time_axis(value: Any) -> bool:
    return isinstance(value, np.ndarray) and value.ndim >= 1


def _npz_bytes(payload: dict[str, Any]) -> bytes | None:
    arrays_only = {k: v for k, v in payload.items() if isinstance(v, np.ndarray)}
    buffer = io.BytesIO()
    try:
        np.savez(buffer, **arrays_only)
    except (TypeError, ValueError):
        return None
    return buffer.getvalue()


def parse_or_demo_error(body: bytes, content_type: str) -> None:
    try:
        demo = parse_demo_body(body, content_type, MAX_STEPS, stored_side=STORED_SIDE)
    except DemoError as exc:
        assert str(exc)
        return
    check_demo(demo)


@FAST
@given(demo_payloads())
def test_parse_demo_body_msgpack(payload: dict[str, Any]) -> None:
    try:
        body = packb(payload)
    except (TypeError, ValueError, OverflowError):  # not encodable: nothing to send
        return
    parse_or_demo_error(body, "application/msgpack")


@FAST
@given(demo_payloads())
def test_parse_demo_body_npz(payload: dict[str, Any]) -> None:
    body = _npz_bytes(payload)
    if body is not None:
        parse_or_demo_error(body, "application/x-npz")


@FAST
@given(
    st.one_of(st.binary(max_size=300), st.binary(max_size=300).map(lambda b: b"PK\x03\x04" + b)),
    st.sampled_from(
        ["application/msgpack", "application/x-npz", "", "application/octet-stream", "text/x"]
    ),
)
def test_parse_demo_body_arbitrary_bytes(body: bytes, content_type: str) -> None:
    parse_or_demo_error(body, content_type)


@FAST
@given(demo_payloads(), st.data())
def test_parse_demo_body_corrupted_npz(payload: dict[str, Any], data: st.DataObject) -> None:
    body = _npz_bytes(payload)
    if body is None:
        return
    corrupted = bytearray(body)
    for _ in range(data.draw(st.integers(1, 3))):
        pos = data.draw(st.integers(0, len(corrupted) - 1))
        corrupted[pos] ^= data.draw(st.integers(1, 255))
    parse_or_demo_error(bytes(corrupted), "application/x-npz")


def _npz_with_member(name: str, member: bytes, method: int = zipfile.ZIP_STORED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        base = make_demo(steps=2, size=8)
        for key, value in base.items():
            if key != name:
                npy = io.BytesIO()
                np.save(npy, value)
                archive.writestr(f"{key}.npy", npy.getvalue())
        archive.writestr(zipfile.ZipInfo(f"{name}.npy"), member, compress_type=method)
    return buffer.getvalue()


def _npy_header(shape: tuple[int, ...], descr: str = "<f8") -> bytes:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return header.getvalue()


@pytest.mark.parametrize(
    "member",
    [
        _npy_header((10**12,)),  # claims 8 TB: must not try to allocate it
        _npy_header((2**40, 8)),
        _npy_header((3, 8)) + b"\x00" * 5,  # truncated data
        b"\x93NUMPY\x01\x00garbage",
        b"\x93NUMPY\x09\x09",  # unknown format version
        _npy_header((2, 8), descr="|O"),  # object array: pickle
    ],
)
def test_hostile_npz_members_are_demo_errors(member: bytes) -> None:
    with pytest.raises(DemoError):
        parse_demo_body(
            _npz_with_member(schema.ACTIONS, member),
            "application/x-npz",
            MAX_STEPS,
            stored_side=STORED_SIDE,
        )


def test_npy_header_claiming_more_than_its_member_is_refused() -> None:
    member = _npy_header((2**27, 8)) + b"\x00" * 64  # header says 8 GiB; data is tiny
    body = _npz_with_member(schema.ACTIONS, member, zipfile.ZIP_DEFLATED)
    assert len(body) < 10_000
    with pytest.raises(DemoError, match="claims shape"):
        parse_demo_body(body, "application/x-npz", MAX_STEPS, stored_side=STORED_SIDE)


def test_npz_bomb_is_refused_before_inflating() -> None:
    """A member that inflates past the limit is refused from the zip directory alone."""
    member = _npy_header((20_000, 8), descr="|u1") + b"\x00" * 160_000
    body = _npz_with_member(schema.ACTIONS, member, zipfile.ZIP_DEFLATED)
    assert len(body) < 10_000
    with pytest.raises(DemoError, match="inflates to"):
        _read_npz(body, max_uncompressed=100_000)
    assert _read_npz(body, 200_000)[schema.ACTIONS].shape == (20_000, 8)  # under that limit


def test_plain_npy_body_is_a_demo_error() -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((2, 8), np.float32))
    with pytest.raises(DemoError, match="npz"):
        parse_demo_body(buffer.getvalue(), "application/x-npz", MAX_STEPS, stored_side=STORED_SIDE)


@FAST
@given(
    st.lists(st.one_of(arrays(max_dims=5, max_side=12), VALUES), min_size=5, max_size=5),
    st.integers(0, 8),
)
def test_validate_demo_arbitrary_arrays(values: list[Any], max_length: int) -> None:
    top, side, wrist, state, actions = values
    try:
        demo = validate_demo(top, side, wrist, state, actions, max_length=max_length)
    except DemoError as exc:
        assert str(exc)
        return
    check_demo(demo, max_steps=max_length)


@pytest.mark.slow
@LONG
@given(st.one_of(observations(), near_valid_observations()))
def test_long_fuzz_observations(obs: dict) -> None:
    check_observation(obs)


@pytest.mark.slow
@LONG
@given(demo_payloads())
def test_long_fuzz_demos(payload: dict[str, Any]) -> None:
    body = _npz_bytes(payload)
    if body is not None:
        parse_or_demo_error(body, "application/x-npz")
    try:
        message = packb(payload)
    except (TypeError, ValueError, OverflowError):
        return
    parse_or_demo_error(message, "application/msgpack")
