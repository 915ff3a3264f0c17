"""Fuzzing the REST API: schemathesis over the OpenAPI spec, and hypothesis bodies over HTTP.

The app runs for real (uvicorn in a thread, inside its lifespan) with the
retrieve-and-play policy and a small encoder. Whatever the request, the answer is
never a 5xx, and a documented status answers with a body that fits its schema.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import requests
import schemathesis
from conftest import TEST_ENCODER, fuzz_settings, make_demo, observation_from
from hypothesis import HealthCheck, given
from hypothesis import strategies as st
from live_server import running_server
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from test_fuzz_wire import structures

from client import schema
from client.wire import packb
from server.settings import Settings

# Every error status the app answers is documented with its body (server/errors.py).
CHECKS = [
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
    content_type_conformance,
]
MSGPACK_CT = "application/msgpack"
MSGPACK = {"content-type": MSGPACK_CT}
TASK = "cube"


class Api:
    def __init__(self, url: str, data_dir: Path) -> None:
        self.url = url
        self.data_dir = data_dir
        self.session = requests.Session()
        self.demo = make_demo(steps=6, size=32, seed=5)
        self.schema = schemathesis.openapi.from_dict(httpx.get(f"{url}/openapi.json").json())

    def reset_task(self) -> None:
        """The known task, with one demo, whatever the fuzzer did to it before."""
        requests.put(f"{self.url}/v1/tasks/{TASK}", json={"prompt": "pick up the cube"})
        listed = requests.get(f"{self.url}/v1/tasks/{TASK}/demos").json()["demos"]
        if not listed:
            response = requests.post(
                f"{self.url}/v1/tasks/{TASK}/demos", data=packb(self.demo), headers=MSGPACK
            )
            assert response.status_code == 201, response.text


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    data_dir = tmp_path_factory.mktemp("fuzz-api")
    config = Settings(data_dir=data_dir, policy="retrieve-and-play", encoder=TEST_ENCODER)
    with running_server(config) as url:
        instance = Api(url, data_dir)
        instance.reset_task()
        yield instance


def operations(api: Api) -> list[Any]:
    return [result.ok() for result in api.schema.get_all_operations()]


def run_schemathesis(api: Api, examples: int) -> list[str]:
    """Every operation in the spec, fuzzed; returns the labels of the operations tested."""
    tested = []
    for operation in operations(api):

        @fuzz_settings(examples, suppress=tuple(HealthCheck))
        @given(case=operation.as_strategy(), known_id=st.booleans())
        def fuzz(case: Any, known_id: bool) -> None:
            if known_id and "task_id" in (case.path_parameters or {}):
                case.path_parameters["task_id"] = TASK
            if known_id and "demo_id" in (case.path_parameters or {}):
                case.path_parameters["demo_id"] = "demo-000001"
            response = case.call(base_url=api.url, session=api.session)
            case.validate_response(response, checks=CHECKS)
            if response.status_code >= 400:
                check_error_body(response.status_code, response.json())

        fuzz()
        api.reset_task()
        tested.append(f"{operation.method.upper()} {operation.path}")
    return tested


def test_schemathesis_no_server_errors(api: Api) -> None:
    tested = run_schemathesis(api, examples=12)
    # The spec covers every REST route the app has (the websocket ones are not in it).
    assert "POST /v1/tasks/{task_id}/demos" in tested
    assert "DELETE /v1/tasks/{task_id}/demos/{demo_id}" in tested
    assert len(tested) >= 10
    health = httpx.get(f"{api.url}/healthz")
    assert health.status_code == 200


def _obs_bodies(api: Api) -> st.SearchStrategy[bytes]:
    """Valid observations with one key set to a fuzzed structure, and raw fuzzed messages."""
    base = observation_from(api.demo, 1)
    keys = st.sampled_from([*base, schema.PROMPT, schema.TASK, "observation/joint_position"])

    def patched(key: str, value: Any) -> bytes:
        obs: dict[str, Any] = dict(base)
        obs[key] = value
        return _raw_pack(obs)

    return st.one_of(
        st.builds(patched, keys, structures(8)),
        structures(12).map(lambda obj: msgpack.packb(obj, use_bin_type=True)),
        st.binary(min_size=1, max_size=200),
    )


def _encode_array(array: np.ndarray) -> dict[bytes, Any]:
    return {
        b"__ndarray__": True,
        b"data": array.tobytes(),
        b"dtype": array.dtype.str,
        b"shape": list(array.shape),
    }


def _raw_pack(obs: dict[str, Any]) -> bytes:
    """Pack with numpy arrays in the openpi encoding, fuzzed maps passed through as they are."""
    return msgpack.packb(obs, default=_encode_array, use_bin_type=True)


def _post(api: Api, path: str, body: bytes, content_type: str) -> httpx.Response:
    return httpx.post(
        f"{api.url}{path}", content=body, headers={"content-type": content_type}, timeout=30
    )


def check_error_body(status: int, body: Any) -> None:
    """Errors are JSON {"detail": ...}: a message, or FastAPI's list of validation errors."""
    assert isinstance(body, dict) and set(body) == {"detail"}, (status, body)
    assert isinstance(body["detail"], str | list), (status, body)
    if isinstance(body["detail"], str):
        assert body["detail"].strip(), (status, body)


def check_client_error_or_ok(response: httpx.Response) -> None:
    assert response.status_code < 500, response.text
    if response.status_code >= 400:
        check_error_body(response.status_code, response.json())


def test_fuzzed_observations_over_http(api: Api) -> None:
    @fuzz_settings(40, suppress=tuple(HealthCheck))
    @given(body=_obs_bodies(api))
    def fuzz(body: bytes) -> None:
        response = _post(api, f"/v1/tasks/{TASK}/infer", body, "application/msgpack")
        check_client_error_or_ok(response)

    fuzz()
    ok = _post(api, f"/v1/tasks/{TASK}/infer", packb(observation_from(api.demo, 2)), MSGPACK_CT)
    assert ok.status_code == 200


def test_fuzzed_demo_uploads_over_http(api: Api) -> None:
    before = requests.get(f"{api.url}/v1/tasks/{TASK}/demos").json()["demos"]

    def patched(key: str, value: Any) -> bytes:
        payload: dict[str, Any] = dict(api.demo)
        payload[key] = value
        return _raw_pack(payload)

    bodies = st.one_of(
        st.builds(patched, st.sampled_from(schema.DEMO_KEYS), structures(6)),
        st.binary(min_size=1, max_size=200).map(lambda b: b"PK\x03\x04" + b),
    )

    @fuzz_settings(25, suppress=tuple(HealthCheck))
    @given(body=bodies, content_type=st.sampled_from([MSGPACK_CT, "application/x-npz", ""]))
    def fuzz(body: bytes, content_type: str) -> None:
        response = _post(api, f"/v1/tasks/{TASK}/demos", body, content_type)
        check_client_error_or_ok(response)
        assert response.status_code != 201, "a fuzzed demo must not be accepted"

    fuzz()
    after = requests.get(f"{api.url}/v1/tasks/{TASK}/demos").json()["demos"]
    assert after == before
    staging = list((api.data_dir / "tasks" / TASK).glob(".staging-*"))
    assert staging == [], "refused uploads leave no staging directories"


@pytest.mark.slow
def test_schemathesis_long(api: Api) -> None:
    run_schemathesis(api, examples=200)
